"""Training on several processes (torchrun) and the threads of each, for 03_train.

Under `torchrun --nproc_per_node N` every rank runs the same script: `dist_init` joins
the process group (NCCL on CUDA, gloo on CPU), `wrap_ddp` wraps the loss module in
DistributedDataParallel, which averages the gradients, `mean_over_ranks` averages a
logged number, and `weights_in_sync` checks after training that the ranks hold the same
weights. With one process (WORLD_SIZE unset or 1) each of them does nothing.
"""
import os

import torch
import torch.distributed as dist
import torch.nn as nn


def dist_init(device):
    """(rank, world, local_rank, device) under torchrun; (0, 1, 0, device) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0, device
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", 0))
    if device.type == "cuda":
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, local_rank, device


def n_cores():
    """The CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:          # not Linux
        return os.cpu_count() or 1


def threads_per_rank(world):
    """The default torch thread count: this node's cores shared by its processes."""
    return max(1, n_cores() // int(os.environ.get("LOCAL_WORLD_SIZE", world)))


def wrap_ddp(module, device, local_rank, find_unused):
    """`module` in DistributedDataParallel (find_unused: some weights get no gradient)."""
    return nn.parallel.DistributedDataParallel(
        module, device_ids=[local_rank] if device.type == "cuda" else None,
        find_unused_parameters=find_unused)


def mean_over_ranks(x, world, device):
    """The mean of the float x over the ranks (each saw its own batch); x with one rank."""
    if world <= 1:
        return x
    t = torch.tensor([x], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t) / world


def weights_in_sync(module, world, device):
    """Whether every rank holds the same weights (DDP averages the gradients, so they
    must): the sum and the sum of squares of all weights, in float64, gathered."""
    flat = torch.cat([p.detach().double().flatten() for p in module.parameters()])
    sums = [torch.zeros(2, dtype=torch.float64, device=device) for _ in range(world)]
    dist.all_gather(sums, torch.stack([flat.sum(), (flat * flat).sum()]))
    return bool(all(torch.equal(s, sums[0]) for s in sums))


def close():
    """Leave the process group, where one was joined."""
    if dist.is_initialized():
        dist.destroy_process_group()
