"""The sensor worker: one daemon thread that runs the blocking driver calls in order.

Blocking I2C never stalls the event loop, and one thread keeps the driver single-threaded. A call
that hangs in the kernel is abandoned (`Worker.call` times out; the daemon starts a new worker).
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
from collections.abc import Callable
from typing import Any


class Worker:
    """One daemon thread running blocking driver calls in order.

    Not an executor: if an I2C transfer hangs in the kernel, the daemon abandons this worker for a
    new one, and a daemon thread does not hold up the process exit the way executor threads do.
    """

    def __init__(self, name: str) -> None:
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            loop, fut, fn, args = item
            try:
                res, exc = fn(*args), None
            except BaseException as e:  # handed to the awaiting task
                res, exc = None, e
            with contextlib.suppress(RuntimeError):  # loop closed: nobody waits any more
                loop.call_soon_threadsafe(settle, fut, res, exc)

    async def call(self, fn: Callable[..., Any], *args: Any, timeout: float | None = None) -> Any:
        """``fn(*args)`` on the thread; TimeoutError after ``timeout`` s (the call itself goes on)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        # a timer on the future, not asyncio.wait_for: no extra task per call at 50 calls/s
        handle = None if timeout is None else loop.call_later(timeout, settle, fut, None, TimeoutError())
        self._q.put((loop, fut, fn, args))
        try:
            return await fut
        finally:
            if handle is not None:
                handle.cancel()

    def close(self) -> None:
        self._q.put(None)


def settle(fut: asyncio.Future[Any], res: Any, exc: BaseException | None) -> None:
    if fut.done():
        return
    if exc is None:
        fut.set_result(res)
    else:
        fut.set_exception(exc)
