"""What machine a job runs on, from /proc/cpuinfo: training cards and benchmarks record it.

Machines of this project's kind differ (Intel or AMD, with or without AVX-512 VNNI): one ran
training steps at 1.05 s with one thread, another at 1.6 s with two and 2.4 s with one, so a
figure means little without the CPU it came from. No dependencies at import (the benchmarks
import it); ``hardware_description`` imports torch when called.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


def cpu_model() -> str:
    return _cpuinfo("model name") or platform.processor() or "unknown CPU"


def cpu_flags() -> set[str]:
    return set((_cpuinfo("flags") or "").split())


def _cpuinfo(field: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def hardware_description(device: torch.device | None = None) -> str:
    """What a job runs on: the CUDA device's name, else the CPU model with torch's thread count.

    ``device``: a ``torch.device`` (default: the first GPU if there is one, else the CPU).
    """
    import torch

    if device is None:
        device = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {cpu_model()}, {torch.get_num_threads()} threads ({os.cpu_count()} cores)"
