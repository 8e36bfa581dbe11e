"""Mixed precision for training: which autocast dtype the hardware runs fast.

`mixed_precision(device)` is 03_train's rule (tools/bench.py train times it beside fp32):
bf16 autocast where the CPU or GPU has bf16 in hardware, fp16 with a GradScaler on a
CUDA GPU without it, fp32 otherwise. The encoder pretraining in lib/vision_probe.py
follows the CPU half of it (`cpu_has_fast_bf16`).
"""
from contextlib import nullcontext

import torch


def cpu_has_fast_bf16():
    """True where the CPU multiplies bf16 in hardware (AMX tiles or AVX-512 BF16): there
    bf16 autocast speeds the step up; elsewhere it emulates bf16 and is slower."""
    cpu = getattr(torch, "cpu", None)
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, n, lambda: False)()) for n in probes)


def mixed_precision(device, enabled=True):
    """(dtype, autocast context factory, GradScaler or None), chosen at run time.
    CUDA: bf16 autocast where the GPU has it (no scaler needed), else fp16 with a
    GradScaler. CPU: bf16 autocast where the CPU has bf16 hardware (AMX / AVX-512 BF16;
    the validation loss matches fp32 at equal steps, docs/benchmarks.md), else fp32.
    enabled=False (--fp32) forces fp32. sota.sinkhorn and the OT cost stay fp32 under
    autocast: Sinkhorn is unstable in low precision, its information sits in the
    kernel's tail."""
    if not enabled:
        return None, nullcontext, None
    if device.type == "cpu":
        if not cpu_has_fast_bf16():
            return None, nullcontext, None
        return torch.bfloat16, (lambda: torch.autocast("cpu", dtype=torch.bfloat16)), None
    if device.type != "cuda":
        return None, nullcontext, None
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda") if dtype == torch.float16 else None
    return dtype, (lambda: torch.autocast("cuda", dtype=dtype)), scaler
