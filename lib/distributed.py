"""Training on several processes (torchrun) and the threads of each, for 03_train.

Under `torchrun --nproc_per_node N` every rank runs the same script: `dist_init` joins
the process group (NCCL on CUDA, gloo on CPU), `wrap_ddp` wraps the loss module in
DistributedDataParallel, which averages the gradients, `mean_over_ranks` averages a
logged number, and `weights_in_sync` checks after training that the ranks hold the same
weights. With one process (WORLD_SIZE unset or 1) each of them does nothing.
`start_ranks` does the first steps of a run: the device, the ranks, the threads.
"""
import os

import torch
import torch.distributed as dist
import torch.nn as nn

from lib.run_files import TrainError


def start_ranks(device, threads, batch_size):
    """--device, torchrun's ranks and the torch threads of this process ->
    (rank, world, local_rank, device, threads). The global batch must split evenly."""
    device = resolve_device(device) if isinstance(device, str) else device
    rank, world, local_rank, device = dist_init(device)
    if batch_size % world:
        raise TrainError(f"--batch-size {batch_size} is not divisible by the "
                         f"{world} ranks")
    if threads is None:
        threads = threads_per_rank(world)
    if device.type == "cpu":
        torch.set_num_threads(int(threads))
    return rank, world, local_rank, device, threads


def resolve_device(name):
    """--device: auto, cpu or cuda -> torch.device (cuda refused where there is none)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device is available (use auto or cpu)")
    return torch.device(name)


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
