"""The update's compute precision: bf16 autocast where the hardware multiplies bf16 natively (CUDA with bf16,
CPUs with AMX or AVX512-BF16), fp32 elsewhere.

Only the denoiser's forward in the update runs in bf16 (torch autocast: matmuls and convolutions); the
weights, the optimizer state, the denoising step's mean and std, the log-probs and the losses stay fp32, so
bf16 changes the rounding of eps and nothing else (its error on the PPO ratio:
docs/decisions/0002-fine-tune-precision.md).
"""

from __future__ import annotations

import contextlib

import torch

PRECISIONS = ("auto", "fp32", "bf16")


def has_native_bf16(device: torch.device) -> bool:
    """Whether `device` multiplies bf16 in hardware (elsewhere bf16 is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        cpu = torch.cpu
        probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
        return any(getattr(cpu, name, lambda: False)() for name in probes)
    return False


def resolve_precision(requested: str, device: torch.device) -> str:
    """`auto` -> bf16 where the device has native bf16, else fp32; `fp32` / `bf16` as asked."""
    if requested not in PRECISIONS:
        raise ValueError(f"--finetune.precision must be one of {PRECISIONS}, got '{requested}'.")
    if requested == "auto":
        return "bf16" if has_native_bf16(device) else "fp32"
    return requested


def autocast(device: torch.device, precision: str):
    """The context the denoiser's forward runs in: bf16 autocast, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def flush_denormals() -> bool:
    """Flush subnormal floats to zero where the CPU supports it: a chain whose noise shrinks towards zero
    otherwise runs the fp32 matmuls on denormals, several times slower. Returns whether it is on."""
    return bool(torch.set_flush_denormal(True))
