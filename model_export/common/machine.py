"""What machine a job runs on, from /proc/cpuinfo: training cards and benchmarks record it.

Machines of this project's kind differ (Intel or AMD, with or without AVX-512 VNNI): one ran
training steps at 1.05 s with one thread, another at 1.6 s with two and 2.4 s with one, so a
figure means little without the CPU it came from. No dependencies: the benchmarks import it.
"""

from __future__ import annotations

import platform
from pathlib import Path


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
