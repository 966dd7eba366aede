"""What a benchmark's figures were measured on: the CPU model, its cores and the vector units that
decide which kernels are fast (a bf16 matmul on a CPU without bf16 units is emulated, ~100x slower).

Every benchmark prints `describe()` with its figures; `bf16_hardware()` decides whether bf16 timings
are worth taking. Reads /proc/cpuinfo (Linux); elsewhere the model is platform.processor() and the
flags are unknown (then bf16 counts as absent).
"""

from __future__ import annotations

import os
import platform
from functools import cache

# Flags of CPUs that compute bf16 natively: AVX-512 BF16 (Cooper Lake, Zen 4+), AMX (Sapphire Rapids+),
# AVX-NE-CONVERT / AVX-VNNI bf16 on newer cores; Arm's bf16 extension.
BF16_FLAGS = ("avx512_bf16", "amx_bf16", "avx_ne_convert", "bf16")


@cache
def _cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "hardware", "cpu model") and not model:
                    model = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine() or "unknown CPU", frozenset(flags)


def cpu_model() -> str:
    return _cpuinfo()[0]


def cpu_flags() -> frozenset[str]:
    return _cpuinfo()[1]


def bf16_hardware() -> bool:
    """True when the CPU has bf16 arithmetic units (else torch emulates bf16 in fp32, slowly)."""
    return any(flag in cpu_flags() for flag in BF16_FLAGS)


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def describe() -> str:
    """One line, e.g. `CPU: AMD EPYC, 2 cores usable, avx2, no avx512, no bf16 hardware`."""
    flags = cpu_flags()
    if not flags:
        units = ["vector units unknown"]
    elif any(f.startswith("avx512") for f in flags):
        units = ["avx512"]
    elif "avx2" in flags:
        units = ["avx2", "no avx512"]
    else:
        units = ["neon" if {"asimd", "neon"} & flags else "no avx2"]
    units.append("bf16 hardware" if bf16_hardware() else "no bf16 hardware")
    return f"CPU: {cpu_model()}, {usable_cores()} cores usable, {', '.join(units)}"
