"""Time for drivers and the emulator: one small `Clock` protocol, three implementations.

Drivers take a clock instead of calling ``time`` so their boot waits (power-up, SW_RESET poll) run
instantly under a `ManualClock` in tests, and the emulator runs faster than real time under a
`ScaledClock`. All times are seconds on a monotonic scale.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds and a blocking wait on the same scale."""

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class SystemClock:
    """Real time (``time.monotonic``): what runs on the hardware."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ManualClock:
    """Time that moves only when told: ``advance(dt)``, and ``sleep`` advances it (tests, replay)."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"ManualClock cannot go backwards (dt = {dt})")
        self._t += dt

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self._t += seconds


class ScaledClock:
    """Emulated time running ``speed`` times faster than the wall clock (emulator `speed` setting)."""

    def __init__(self, speed: float = 1.0, start: float = 0.0) -> None:
        if not speed > 0:
            raise ValueError(f"ScaledClock speed must be > 0 (got {speed})")
        self.speed = float(speed)
        self._start = float(start)
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return self._start + (time.monotonic() - self._wall0) * self.speed

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.speed)
