"""Clocks behind `client.interfaces.Clock`.

`WallClock` drives real robots. `ManualClock` only moves when told (or when someone sleeps
until a later time), which makes executor and watchdog tests exact to the microsecond and
lets the simulator advance time on each step.
"""

from __future__ import annotations

import threading
import time

from client.interfaces import Clock


class WallClock(Clock):
    """Monotonic seconds (not Unix time: it never jumps when NTP adjusts the system clock)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        delay = t_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class ManualClock(Clock):
    """A clock that advances only through `advance`, `set` or `sleep_until`."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt_s: float) -> float:
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        with self._lock:
            self._t += dt_s
            return self._t

    def set(self, t_s: float) -> None:
        with self._lock:
            if t_s < self._t:
                raise ValueError(f"a clock cannot go backwards: {t_s} < {self._t}")
            self._t = float(t_s)

    def sleep_until(self, t_s: float) -> None:
        with self._lock:
            self._t = max(self._t, float(t_s))
