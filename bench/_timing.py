"""What every benchmark shares: the machine it ran on, and interleaved round-robin timing.

Machines of this project's kind differ (Intel or AMD, with or without AVX-512 VNNI), so every
benchmark prints :func:`machine` and compares only ratios measured side by side in one run.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

from model_export.common.machine import cpu_flags, cpu_model

# The CPU features onnxruntime's int8 kernels use when present.
INT8_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")

TIMED_PER_ROUND = 2


def machine() -> str:
    """One line: CPU model, cores, its int8-relevant flags and the load average."""
    flags = cpu_flags()
    int8 = " ".join(f for f in INT8_FLAGS if f in flags) or "none"
    return (
        f"CPU: {cpu_model()}, {os.cpu_count()} cores; int8 flags: {int8}; "
        f"load average {load_average()}"
    )


def load_average() -> str:
    """The 1, 5 and 15 minute load averages: a busy machine makes every figure slower."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def interleaved_times(
    variants: dict[str, Callable[[], object]],
    reps: int,
    deadline: float | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, list[float]]:
    """Seconds per timed call, per variant: one warm-up call each, then ``reps`` rounds of
    every variant in turn, so that background load hits every variant alike.

    ``deadline`` (a ``time.perf_counter()`` value) ends the run after the first round that
    finishes past it; ``progress`` is told each finished round's number (1-based).
    """
    times: dict[str, list[float]] = {name: [] for name in variants}
    for fn in variants.values():  # warm-up
        fn()
    for done in range(1, reps + 1):
        for name, fn in variants.items():
            # An untimed call first: it absorbs the previous variant's still-spinning
            # threads (torch's OpenMP pool spins after a parallel region), so each variant
            # is timed warm, back to back, as a loaded service runs it. (Sleeping
            # instead lets this VM's idle vCPUs be descheduled, which slows every variant
            # unevenly.)
            fn()
            for _ in range(TIMED_PER_ROUND):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        if progress is not None:
            progress(done)
        if deadline is not None and time.perf_counter() > deadline:
            break
    return times
