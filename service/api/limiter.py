"""Bounded concurrency with a bounded queue, and the inference thread pool.

``max_concurrency`` model calls run at once; up to ``max_queue`` more wait. A request beyond
that is refused at once (503 + Retry-After) instead of piling up latency for everyone. A
request that times out answers 504 but keeps its slot until its thread finishes: the thread
cannot be interrupted, and counting it keeps the limit true.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from service.api.errors import OverloadedError, RequestTimeoutError

T = TypeVar("T")


class Limiter:
    def __init__(self, max_concurrency: int, max_queue: int, retry_after_s: int) -> None:
        self.capacity = max_concurrency + max_queue
        self.retry_after_s = retry_after_s
        self.admitted = 0  # running + waiting (+ timed out but still running)
        self._sem = asyncio.Semaphore(max_concurrency)
        self._executor = ThreadPoolExecutor(max_concurrency, thread_name_prefix="mmrnet-infer")

    def admit(self) -> None:
        """Take a place or raise ``OverloadedError``; the caller must ``leave`` or ``run``."""
        if self.admitted >= self.capacity:
            raise OverloadedError(
                f"server busy: {self.capacity} requests running or queued; retry later",
                code="queue_full",
                headers={"Retry-After": str(self.retry_after_s)},
            )
        self.admitted += 1

    def leave(self) -> None:
        self.admitted -= 1

    async def run(self, fn: Callable[[], T], deadline: float) -> T:
        """Run ``fn`` in the pool once a slot is free; takes over the caller's admission."""
        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(self._sem.acquire(), max(deadline - loop.time(), 0.001))
        except TimeoutError:
            self.leave()
            raise RequestTimeoutError("timed out waiting for a free inference slot") from None
        except BaseException:
            self.leave()
            raise
        fut = loop.run_in_executor(self._executor, fn)

        def _release(_: object) -> None:
            self._sem.release()
            self.leave()

        fut.add_done_callback(_release)
        try:
            return await asyncio.wait_for(asyncio.shield(fut), max(deadline - loop.time(), 0.001))
        except TimeoutError:
            raise RequestTimeoutError("request exceeded the per-request time limit") from None

    def shutdown(self) -> None:
        """Finish what is running (graceful shutdown), then stop the threads."""
        self._executor.shutdown(wait=True)
