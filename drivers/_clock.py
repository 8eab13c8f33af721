"""Simulated time shared by the mock drivers.

Every mock reads the time from one `SimClock` and waits on it, so timestamps stay consistent
across devices (a pushbroom line's timestamp and the rail position it reports agree) whatever
the time scale: 1.0 runs in real time, 10.0 ten times faster, and 0.0 as fast as the machine
can, with simulated time jumping straight to the next pending wake-up once every task is idle.

Two things are not sleeps and must not let virtual time run on: blocking work handed to a
thread (rendering, physics), which takes no simulated time and holds the clock while it runs
(`SimClock.hold`), and a wait for what another task or process does, such as the rail starting
on a command still on the bus (`Clock.wait_for`).
"""

# ruff: noqa: ASYNC109 -- a wait's timeout is in this clock's seconds, not asyncio's

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Protocol, TypeVar, runtime_checkable

__all__ = ["Clock", "Offload", "SimClock", "run_inline"]

T = TypeVar("T")

logger = logging.getLogger(__name__)

# Loop iterations to wait before jumping virtual time: a task woken by a jump usually needs a
# few iterations (an event set, a future resolved, a generator resumed) to register its next
# sleep, and jumping earlier would skip past a wake-up it is about to ask for.
_SETTLE_ROUNDS = 8
# Wall seconds between checks of a `wait_for` condition at scale 0 that no clock activity
# re-checks (a readback that another process updates).
_WAIT_FOR_WALL_POLL = 0.005


@runtime_checkable
class Clock(Protocol):
    """The time source a driver measures its waits and timestamps on."""

    def now(self) -> float:
        """The current time in seconds."""
        ...

    async def sleep(self, dt: float) -> None:
        """Wait `dt` seconds of this clock's time."""
        ...

    async def wait_for(self, condition: Callable[[], bool], timeout: float, *, poll: float) -> bool:
        """Wait until `condition()` holds, checking at least every `poll` seconds.

        For conditions that another task or process makes true (a rail that starts moving
        on a command), not for the passing of time.

        Returns:
            Whether the condition held; False once `timeout` seconds have passed without it.
        """
        ...


class Offload(Protocol):
    """Runs a blocking callable away from the event loop and awaits its result.

    A simulated cell passes one to its mocks so that rendering and physics leave the loop
    free; the work takes no simulated time.
    """

    def __call__(self, work: Callable[[], T], /) -> Awaitable[T]:
        """Start `work()`; the awaitable gives its result or raises its exception."""
        ...


async def run_inline(work: Callable[[], T], /) -> T:
    """The default `Offload`: run `work()` right here, on the event loop's thread."""
    return work()


class SimClock:
    """A clock for simulated devices, with a time scale.

    With `time_scale > 0`, simulated time is `start + scale * elapsed wall time`, and `sleep(dt)`
    waits `dt / scale` wall seconds. With `time_scale == 0`, time is virtual: it stands still
    while any task can run and jumps to the earliest pending `sleep` deadline when the event
    loop has been idle for a few iterations, so a 100 s rail sweep takes milliseconds. In that
    mode, a task waiting on something other than the clock (a thread, a socket) does not hold
    time back; blocking work that must take no simulated time holds it explicitly (`hold`,
    `release`), and `wait_for` waits for a condition without driving time on.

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
        self._settle_rounds = 0
        self._holds = 0
        self._watchers: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []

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

    def restart(self, start: float = 0.0) -> None:
        """Set the time back to `start`, as if the clock had just been made.

        For a simulated cell between cycles, so that every cycle runs on the same instants:
        the floating-point results of `now() - t0` and of a sum of sleeps depend on the size
        of the times involved, not only on their differences, so a cycle that starts at
        t = 5000 s does not reproduce, bit for bit, one that starts at t = 0. The devices
        that stamped times on this clock must restart with it (`MockDevice.restore`).

        A pending `sleep` keeps the time it has left to wait. Call it on the event loop's
        thread.
        """
        shift = float(start) - self.now()
        self._start = float(start)
        self._wall_origin = time.monotonic()
        self._virtual_now = float(start)
        if self._sleepers:
            self._sleepers = [(at + shift, n, f) for at, n, f in self._sleepers]
            heapq.heapify(self._sleepers)

    def hold(self) -> None:
        """Keep virtual time where it is until the matching `release()`.

        For work that takes no simulated time but runs outside the event loop (a render in a
        worker thread): without a hold, the loop would go idle while it runs and time would
        jump to the next sleeper's deadline, so a rail would move on during a line's render.
        Holds nest. With `time_scale > 0` time is wall time and a hold changes nothing.
        Call it, and `release`, on the event loop's thread.
        """
        self._holds += 1

    def release(self) -> None:
        """End one `hold()`; time jumps again once the last hold is released.

        Raises:
            RuntimeError: If no hold is active.
        """
        if self._holds <= 0:
            raise RuntimeError("SimClock.release() without a matching hold()")
        self._holds -= 1
        if self._holds == 0 and self.time_scale == 0 and (self._sleepers or self._watchers):
            self._schedule_jump(asyncio.get_running_loop())

    async def wait_for(self, condition: Callable[[], bool], timeout: float, *, poll: float) -> bool:
        """Wait until `condition()` holds, or `timeout` seconds pass.

        With `time_scale > 0`, the condition is checked every `poll` seconds of simulated time
        and `timeout` counts simulated seconds. With `time_scale == 0`, the wait does not drive
        virtual time: the condition is checked whenever time is about to jump (so it is seen
        at the simulated instant it became true) and every few wall milliseconds, and
        `timeout` counts wall seconds: what is awaited comes from another task or process (a
        command still on the bus), and virtual time may pass arbitrarily fast, or not at all,
        meanwhile.

        Args:
            condition: Checked on the event loop's thread; must not block.
            timeout: Seconds to wait at most, > 0.
            poll: Seconds of simulated time between checks when `time_scale > 0`, > 0.

        Returns:
            True once the condition holds, False on timeout.

        Raises:
            ValueError: If `timeout` or `poll` is not a positive finite number.
        """
        for name, value in (("timeout", timeout), ("poll", poll)):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"wait_for needs a finite {name} > 0, got {value!r}")
        if condition():
            return True
        if self.time_scale > 0:
            deadline = self.now() + timeout
            while True:
                remaining = deadline - self.now()
                if remaining <= 0:
                    return False
                await self.sleep(min(remaining, poll))
                if condition():
                    return True
        loop = asyncio.get_running_loop()
        wall_deadline = loop.time() + timeout
        future: asyncio.Future[None] = loop.create_future()
        watcher = (condition, future)
        self._watchers.append(watcher)
        try:
            while True:
                remaining = wall_deadline - loop.time()
                if remaining <= 0:
                    return condition()
                # Not wait_for(): the future outlives a check that times out.
                await asyncio.wait({future}, timeout=min(remaining, _WAIT_FOR_WALL_POLL))
                if future.done():
                    future.result()  # raises what the condition raised
                    return True
                if condition():
                    return True
        finally:
            self._watchers.remove(watcher)
            future.cancel()

    def _schedule_jump(self, loop: asyncio.AbstractEventLoop) -> None:
        # Every new sleeper and every release starts the count of quiet iterations afresh.
        # Counting on from an earlier start could jump in the very iteration in which a task
        # woken by that release (a line render's result handed back from the world thread)
        # runs, before it asks for its next sleep: time would then pass that sleep's
        # deadline, and a camera's next exposure would start late (seen under load).
        self._settle_rounds = _SETTLE_ROUNDS
        if not self._jump_pending:
            self._jump_pending = True
            loop.call_soon(self._settle, loop)

    def _settle(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._settle_rounds > 0:
            self._settle_rounds -= 1
            loop.call_soon(self._settle, loop)
            return
        self._jump_pending = False
        if self._notify_watchers():
            # A waiter's condition came true at this instant: let it run before time moves.
            self._schedule_jump(loop)
            return
        if self._holds:
            return  # the last release() schedules the jump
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

    def _notify_watchers(self) -> bool:
        notified = False
        for condition, future in self._watchers:
            if future.done():
                continue
            try:
                met = condition()
            except Exception as exc:  # the waiter raises it, not the loop's callback
                future.set_exception(exc)
                notified = True
                continue
            if met:
                future.set_result(None)
                notified = True
        return notified
