"""``ServerThread``: an asyncio server on its own event loop in a daemon thread — the one hosting of the emulator,
the operator interface and the log playback, so that their callbacks run on one loop and other threads reach them
only through ``call``."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Awaitable, Callable
from typing import TypeVar

T = TypeVar("T")


class ServerThread:
    """An asyncio server on its own event loop in a daemon thread.

    ``serve`` binds and starts serving (its failure, e.g. a port in use, is re-raised by ``start``); then ``run``
    runs until it returns or ``stop`` is called (without ``run``: until ``stop``), and ``shutdown`` always follows.
    The server's callbacks run on that loop only; other threads reach it through ``call``.
    """

    def __init__(
        self,
        name: str,
        serve: Callable[[], Awaitable[None]],
        shutdown: Callable[[], Awaitable[None]],
        run: Callable[[asyncio.Event], Awaitable[None]] | None = None,
    ) -> None:
        self.name = name
        self._serve = serve
        self._shutdown = shutdown
        self._run = run
        self.error: BaseException | None = None  # why serving failed or ended early
        self.finished = threading.Event()  # the loop has ended (stopped, ``run`` over, or failed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    def start(self, timeout_s: float = 10.0) -> None:
        """Serve in the background; returns once ``serve`` has bound, re-raising its failure."""
        self._ready.clear()
        self.finished.clear()
        self.error = None
        self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"{self.name} did not start")
        if self.error is not None:
            raise self.error

    def _main(self) -> None:
        try:
            asyncio.run(self._body())
        except BaseException as exc:  # surfaced through start() or .error
            self.error = exc
        finally:
            self._ready.set()
            self.finished.set()

    async def _body(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = stop = asyncio.Event()
        try:
            await self._serve()
        except BaseException as exc:  # re-raised by start()
            self.error = exc
            return
        self._ready.set()
        try:
            await (stop.wait() if self._run is None else self._run(stop))
        finally:
            await self._shutdown()

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the server's loop (to inspect or change state without racing the server)."""
        assert self._loop is not None, "start() first"

        async def wrapper() -> T:
            return fn()

        return asyncio.run_coroutine_threadsafe(wrapper(), self._loop).result(timeout_s)

    def stop(self, timeout_s: float | None = 10.0, *, join: bool = True) -> bool:
        """Stop serving (thread-safe; ``join=False`` from a signal handler); True if it was running."""
        loop, stop, thread = self._loop, self._stop, self._thread
        if loop is None or stop is None or thread is None:
            return False
        with contextlib.suppress(RuntimeError):  # the loop already closed
            loop.call_soon_threadsafe(stop.set)
        if join:
            thread.join(timeout_s)
            self._loop = self._thread = None
        return True

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
