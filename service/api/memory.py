"""Returning freed memory to the OS (glibc), so a burst of large uploads does not leave the
process hundreds of MB bigger for good.

glibc serves large allocations with ``mmap`` and unmaps them on free, but it raises that
threshold dynamically up to 32 MiB after large frees: the next 31 MiB upload buffers then come
from the heap, and the heap rarely shrinks (measured: nine concurrent 31 MiB uploads left
+571 MB). Fixing the threshold at 1 MiB keeps large buffers on ``mmap``; ``trim`` hands back
what smaller frees leave at the top of the heaps. Elsewhere (musl, macOS) both do nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
from functools import cache

log = logging.getLogger("mmrnet.api")
M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter numbers (malloc.h)
MMAP_THRESHOLD_BYTES = 1024 * 1024


@cache
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        libc.mallopt  # noqa: B018 - glibc only
        libc.malloc_trim  # noqa: B018
    except (OSError, AttributeError):
        return None
    return libc


def configure_allocator() -> bool:
    """Fix glibc's mmap threshold (process-wide, idempotent); False where it is not glibc."""
    libc = _libc()
    if libc is None:
        return False
    ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    if not ok:
        log.warning("mallopt(M_MMAP_THRESHOLD) failed; freed upload memory may stay held")
    return ok


def trim() -> bool:
    """Give free heap memory back to the OS (``malloc_trim(0)``); True if any was released."""
    libc = _libc()
    return bool(libc.malloc_trim(0)) if libc is not None else False
