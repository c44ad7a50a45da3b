"""What this machine can do: whether bf16 matrix products are native here, and a one-line description of the
machine that every benchmark table records.

bf16 pays only where the hardware multiplies in it: a CPU with AVX-512 BF16 or AMX (Intel Sapphire Rapids and
later, AMD Zen 4 and later; oneDNN's bf16 kernels), or a GPU of compute capability 8.0 or more (tensor cores).
Elsewhere torch emulates it, converting every operand to fp32 and back: on an AVX2-only AMD EPYC a stacked
[8,16,400] x [8,400,300] product took 622 us in fp32 and 12,087 us in bf16 (19x, ``benchmarks/README.md``).
Torch's CPU capability (``DEFAULT``, ``AVX2``, ``AVX512``) does not say whether AVX-512 BF16 is there, so on
Linux the CPU's flags in ``/proc/cpuinfo`` decide.
"""

from __future__ import annotations

import functools
import logging
import os
import platform as host  # the standard library's; this package never names a module ``platform``
from pathlib import Path

import torch

__all__ = ["BF16_CPU_FLAGS", "cpu_capability", "cpu_flags", "cpu_model", "machine_description", "native_bf16",
           "warn_if_emulated", "warned"]

#: CPU flags (``/proc/cpuinfo``) of native bf16 arithmetic: x86's AVX-512 BF16 and AMX, aarch64's BF16.
BF16_CPU_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "amx_tile", "bf16"})
#: Where the CPU's flags come from (tests point it elsewhere).
CPUINFO = Path("/proc/cpuinfo")
#: The device types this process has warned about (the warning is once per process, not once per pack).
warned: set[str] = set()
log = logging.getLogger(__name__)


def cpu_capability() -> str:
    """Torch's vector instruction set for this CPU: ``AVX2``, ``AVX512``, ``DEFAULT``, ..."""
    return str(torch.backends.cpu.get_cpu_capability())


@functools.lru_cache(maxsize=None)
def _cpuinfo(path: Path) -> tuple[str, frozenset[str]]:
    # (model name, flags) of the first processor listed; empty where the file is not there (not Linux).
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "", frozenset()
    model, flags = "", frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:  # x86 says flags, aarch64 features
            flags = frozenset(value.split())
    return model, flags


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (empty where there is none)."""
    return _cpuinfo(CPUINFO)[1]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else what the standard library says, else ``unknown CPU``)."""
    return _cpuinfo(CPUINFO)[0] or host.processor() or host.machine() or "unknown CPU"


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether bf16 matrix products run natively on ``device``: a CPU with AVX-512 BF16 or AMX (or aarch64's
    BF16), a CUDA GPU of compute capability 8.0 or more; elsewhere torch emulates them, several times slower."""
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return False
        major, minor = torch.cuda.get_device_capability(dev)
        return (major, minor) >= (8, 0) and torch.cuda.is_bf16_supported()
    if dev.type != "cpu":
        return False
    capability = cpu_capability().upper()
    return "BF16" in capability or "AMX" in capability or bool(cpu_flags() & BF16_CPU_FLAGS)


def _emulated_line(dev: torch.device) -> str:
    # The one-line warning: what this device lacks, and what to choose instead.
    if dev.type == "cuda":
        major, minor = torch.cuda.get_device_capability(dev) if torch.cuda.is_available() else (0, 0)
        where = f"GPU ({torch.cuda.get_device_name(dev) if torch.cuda.is_available() else 'no CUDA'}, " \
                f"compute capability {major}.{minor}, below 8.0)"
    else:
        where = f"CPU ({cpu_capability()}, no AVX-512 BF16/AMX)"
    return (f"bf16 is emulated on this {where}: expect it several times slower than fp32; "
            'use precision = "fp32" or "auto"')


def warn_if_emulated(device: torch.device | str) -> bool:
    """Log one warning line, once per process and device type, if bf16 is emulated on ``device``; returns
    whether it is emulated."""
    dev = torch.device(device)
    if native_bf16(dev):
        return False
    if dev.type not in warned:
        warned.add(dev.type)
        log.warning(_emulated_line(dev))
    return True


def machine_description(device: torch.device | str | None = None) -> str:
    """One line naming this machine as a benchmark table should record it: the CPU model, torch's CPU
    capability, whether bf16 is native, the CPU count and torch's version; and the GPU where CUDA is there
    (``device`` a CUDA device, or None and one is available)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 0
    bf16 = "native bf16" if native_bf16("cpu") else "bf16 emulated"
    text = f"{cpu_model()}, torch CPU capability {cpu_capability()} ({bf16}), {cpus} CPUs, torch {torch.__version__}"
    dev = torch.device(device) if device is not None else None
    if (dev is None or dev.type == "cuda") and torch.cuda.is_available():
        dev = dev if dev is not None else torch.device("cuda")
        major, minor = torch.cuda.get_device_capability(dev)
        gpu_bf16 = "native bf16" if native_bf16(dev) else "bf16 emulated"
        text += f"; GPU {torch.cuda.get_device_name(dev)} (compute capability {major}.{minor}, {gpu_bf16})"
    return text
