"""Which floating-point precision the model computes in, chosen from what this CPU does natively.

bfloat16 pays only where the CPU has bf16 instructions (x86 AVX512-BF16 or AMX, Arm's BF16 extension);
elsewhere torch emulates it and it is far slower than float32 (on an AVX2-only AMD EPYC: a 3-layer,
32-channel conv stack 68x, a 4800 x 33 x 4800 ``bmm`` 7x). So ``auto`` means bfloat16 only where native.
"""

from __future__ import annotations

import functools
import platform
from dataclasses import dataclass
from pathlib import Path

import torch

from recon.config import PRECISIONS


@dataclass(frozen=True)
class CpuInfo:
    """What the precision choice is based on, for reports and benchmark output."""

    model: str
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    capability: str
    """torch's vectorised kernel level (``torch.backends.cpu.get_cpu_capability()``: AVX2, AVX512, ...)."""
    native_bf16: bool
    """Whether the CPU computes bfloat16 natively."""
    flags: str
    """The CPU's feature flags as the kernel lists them (``/proc/cpuinfo`` flags / Features), space-separated."""


@functools.cache
def cpu_info() -> CpuInfo:
    """This machine's CPU, probed once per process."""
    return CpuInfo(
        model=_cpu_model(),
        capability=torch.backends.cpu.get_cpu_capability(),
        native_bf16=_native_bf16(),
        flags=_cpuinfo_field("flags") or _cpuinfo_field("Features"),
    )


def compute_dtype(precision: str, device: torch.device | str = "cpu") -> torch.dtype:
    """The dtype of the encoder's convolutions and the matching shortlist for a ``model.precision`` value.

    ``auto``: bfloat16 on a CPU with native bf16, float32 on any other CPU. On a GPU ``auto`` is float32
    too (the paper's precision; bf16 there is a choice to make explicitly).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (one of {', '.join(PRECISIONS)})")
    if precision == "auto":
        native = torch.device(device).type == "cpu" and cpu_info().native_bf16
        return torch.bfloat16 if native else torch.float32
    return torch.bfloat16 if precision == "bfloat16" else torch.float32


def precision_report(precision: str) -> dict[str, object]:
    """The CPU (model, torch capability, native bf16, flags) and the dtype ``precision`` resolves to, for JSON."""
    info = cpu_info()
    return {
        "cpu_model": info.model,
        "cpu_capability": info.capability,
        "native_bf16": info.native_bf16,
        "precision": precision,
        "compute_dtype": str(compute_dtype(precision)).removeprefix("torch."),
        "cpu_flags": info.flags,
    }


def cpu_summary(report: dict[str, object]) -> str:
    """One line of a ``precision_report``: CPU model, capability, native bf16, the choice, and the flags."""
    native = "yes" if report["native_bf16"] else "no"
    return (
        f"CPU {report['cpu_model']} ({report['cpu_capability']}, native bf16: {native}); "
        f"model.precision={report['precision']} -> {report['compute_dtype']}; flags: {report['cpu_flags']}"
    )


def _native_bf16() -> bool:
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64", "i686"):
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    if machine in ("aarch64", "arm64"):
        return "bf16" in _cpuinfo_field("Features").split()
    return False


def _cpu_model() -> str:
    return _cpuinfo_field("model name") or platform.processor() or platform.machine() or "unknown"


def _cpuinfo_field(name: str) -> str:
    """The first ``name : value`` line of /proc/cpuinfo; empty where there is none (not Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == name:
            return value.strip()
    return ""
