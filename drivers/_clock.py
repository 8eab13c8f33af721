"""Simulated time shared by the mock drivers.

Every mock reads the time from one `SimClock` and waits on it, so timestamps stay consistent
across devices (a pushbroom line's timestamp and the rail position it reports agree) whatever
the time scale: 1.0 runs in real time, 10.0 ten times faster, and 0.0 as fast as the machine
can, with simulated time jumping straight to the next pending wake-up once every task is idle.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import math
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "SimClock"]

logger = logging.getLogger(__name__)

# Loop iterations to wait before jumping virtual time: a task woken by a jump usually needs a
# few iterations (an event set, a future resolved, a generator resumed) to register its next
# sleep, and jumping earlier would skip past a wake-up it is about to ask for.
_SETTLE_ROUNDS = 8


@runtime_checkable
class Clock(Protocol):
    """The time source a driver measures its waits and timestamps on."""

    def now(self) -> float:
        """The current time in seconds."""
        ...

    async def sleep(self, dt: float) -> None:
        """Wait `dt` seconds of this clock's time."""
        ...


class SimClock:
    """A clock for simulated devices, with a time scale.

    With `time_scale > 0`, simulated time is `start + scale * elapsed wall time`, and `sleep(dt)`
    waits `dt / scale` wall seconds. With `time_scale == 0`, time is virtual: it stands still
    while any task can run and jumps to the earliest pending `sleep` deadline when the event
    loop has been idle for a few iterations, so a 100 s rail sweep takes milliseconds. In that
    mode, a task waiting on something other than the clock (a thread, a socket) does not hold
    time back.

    Args:
        time_scale: Simulated seconds per wall-clock second; 0 runs as fast as possible.
        start: The simulated time at construction, in seconds.

    Raises:
        ValueError: If `time_scale` is negative or not finite.
    """

    def __init__(self, time_scale: float = 1.0, *, start: float = 0.0) -> None:
        if not math.isfinite(time_scale) or time_scale < 0:
            raise ValueError(f"time_scale must be finite and >= 0, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._start = float(start)
        self._wall_origin = time.monotonic()
        self._virtual_now = float(start)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._order = itertools.count()
        self._jump_pending = False

    def __repr__(self) -> str:
        return f"SimClock(time_scale={self.time_scale!r}, now={self.now():.6f})"

    def now(self) -> float:
        """The current simulated time in seconds."""
        if self.time_scale == 0:
            return self._virtual_now
        return self._start + (time.monotonic() - self._wall_origin) * self.time_scale

    async def sleep(self, dt: float) -> None:
        """Wait `dt` seconds of simulated time.

        Args:
            dt: Seconds of simulated time, >= 0.

        Raises:
            ValueError: If `dt` is negative or NaN.
        """
        if not dt >= 0:
            raise ValueError(f"sleep needs dt >= 0, got {dt!r}")
        if self.time_scale > 0:
            await asyncio.sleep(dt / self.time_scale)
            return
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        heapq.heappush(self._sleepers, (self._virtual_now + dt, next(self._order), future))
        self._schedule_jump(loop)
        # A cancelled sleep cancels its future; the jump skips done futures.
        await future

    def _schedule_jump(self, loop: asyncio.AbstractEventLoop) -> None:
        if not self._jump_pending:
            self._jump_pending = True
            loop.call_soon(self._settle, loop, _SETTLE_ROUNDS)

    def _settle(self, loop: asyncio.AbstractEventLoop, rounds: int) -> None:
        if rounds > 0:
            loop.call_soon(self._settle, loop, rounds - 1)
            return
        self._jump_pending = False
        while self._sleepers and self._sleepers[0][2].done():
            heapq.heappop(self._sleepers)
        if not self._sleepers:
            return
        self._virtual_now = max(self._virtual_now, self._sleepers[0][0])
        while self._sleepers and self._sleepers[0][0] <= self._virtual_now:
            _, _, future = heapq.heappop(self._sleepers)
            if not future.done():
                future.set_result(None)
        if self._sleepers:
            self._schedule_jump(loop)
