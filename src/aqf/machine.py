"""Facts about the machine a number was measured on (reports and benchmark JSON carry them)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def hardware() -> dict:
    """CPU model, cores, memory, torch and accelerator of this machine."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        kb = int(next(x for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemTotal")).split()[1])
        mem = round(kb / 2**20, 1)
    except (OSError, StopIteration, ValueError):
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "accelerator": gpu or "none (CPU)",
        "platform": platform.platform(),
    }


__all__ = ["hardware"]
