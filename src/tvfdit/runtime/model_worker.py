"""The policy server's one model worker: which waiting request the model runs next (stdlib only).

Each connection has at most one request in flight (the server reads a connection's next message only
after answering the last), so serving the waiting requests in arrival order is round-robin over the
connections: a request waits behind at most one request of each other connection. Requests of
*priority* connections (the robot's, see :mod:`tvfdit.runtime.server`) go first, so the robot waits
for at most the one request the model is running when it asks, whatever the other clients do.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


class RequestAbandoned(Exception):
    """The asking connection closed before the model ran its request, so it was not run."""


@dataclass
class _Job:
    args: Any
    future: asyncio.Future[Any]
    wanted: Callable[[], bool]  # False once the asking connection has gone: the job is skipped


class ModelWorker:
    """Runs ``fn(args)`` for one request at a time in a worker thread, priority requests first.

    ``await worker.submit(args, priority, wanted)`` returns ``(result, t_start, t_end)`` (perf_counter
    seconds) or raises what ``fn`` raised. Start it inside the event loop with :meth:`start`.
    """

    def __init__(self, fn: Callable[[Any], Any]) -> None:
        self.fn = fn
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="tvfdit-serve"
        )
        self._queues: tuple[deque[_Job], deque[_Job]] = (deque(), deque())  # (priority, others)
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self.served = 0
        self.busy = False  # the model is running a request

    @property
    def waiting(self) -> int:
        """Requests waiting for the model (not counting the one it runs)."""
        return len(self._queues[0]) + len(self._queues[1])

    def start(self) -> None:
        self._wake = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="tvfdit-model-worker")

    async def submit(self, args: Any, priority: bool, wanted: Callable[[], bool] = lambda: True) -> Any:
        if self._wake is None:
            raise RuntimeError("ModelWorker.submit() before start()")
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._queues[0 if priority else 1].append(_Job(args, future, wanted))
        self._wake.set()
        return await future

    def _next(self) -> _Job | None:
        for queue in self._queues:
            while queue:
                job = queue.popleft()
                if job.future.done():
                    continue
                if job.wanted():
                    return job
                job.future.set_exception(RequestAbandoned("the client left before the model ran its request"))
        return None

    def _call(self, args: Any) -> tuple[Any, float, float]:
        t0 = time.perf_counter()
        result = self.fn(args)
        return result, t0, time.perf_counter()

    async def _run(self) -> None:
        assert self._wake is not None
        loop = asyncio.get_running_loop()
        while True:
            job = self._next()
            if job is None:
                self._wake.clear()
                await self._wake.wait()
                continue
            self.busy = True
            try:
                result = await loop.run_in_executor(self._executor, self._call, job.args)
            except Exception as exc:  # the model's failure belongs to this request only
                if not job.future.done():
                    job.future.set_exception(exc)
            else:
                if not job.future.done():
                    job.future.set_result(result)
            finally:
                self.busy = False
            self.served += 1

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for queue in self._queues:
            for job in queue:
                job.future.cancel()
            queue.clear()
        self._executor.shutdown(wait=False, cancel_futures=True)
