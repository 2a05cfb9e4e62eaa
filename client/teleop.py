"""Teleoperation sources for recording demonstrations: each control tick they give one 6-D
delta end-effector action (the same convention as the policy's, `ht_service.geometry`), which
goes through the same safety layer as a policy's actions.

Pluggable: anything with ``action(now_s) -> (6,)``, ``finished`` / ``success`` and ``close()``
is a `TeleopSource`. Built in: `KeyboardTeleop` (a terminal, no extra packages),
`SpaceMouseTeleop` (pyspacemouse, import-guarded) and `ScriptedTeleop` (a function of time).
"""

from __future__ import annotations

import os
import select
import sys
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class TeleopSource(Protocol):
    finished: bool
    success: bool | None

    def action(self, now_s: float) -> np.ndarray: ...

    def close(self) -> None: ...


# Key -> (axis, sign); axes 0..2 translate (base frame), 3..5 rotate (roll, pitch, yaw).
KEYMAP: dict[str, tuple[int, float]] = {
    "w": (0, +1), "s": (0, -1),
    "a": (1, +1), "d": (1, -1),
    "r": (2, +1), "f": (2, -1),
    "j": (3, +1), "l": (3, -1),
    "i": (4, +1), "k": (4, -1),
    "q": (5, +1), "e": (5, -1),
}  # fmt: skip
KEY_HELP = (
    "keys: w/s +-x  a/d +-y  r/f +-z  j/l roll  i/k pitch  q/e yaw  "
    "Enter: done (success)  n: done (failure)  Ctrl-C: stop"
)


class KeyboardTeleop:
    """Each key press moves one step along its axis; holding a key (terminal auto-repeat)
    moves continuously. Reads a file descriptor without blocking; on a terminal it switches to
    cbreak mode so keys arrive without Enter, and restores the terminal on close."""

    def __init__(
        self,
        fd: int | None = None,
        *,
        step_m: float = 0.004,
        step_rad: float = 0.02,
    ) -> None:
        if step_m <= 0 or step_rad <= 0:
            raise ValueError(f"step_m and step_rad must be positive, got {step_m}, {step_rad}")
        self.fd = sys.stdin.fileno() if fd is None else int(fd)
        self.step = np.array([step_m] * 3 + [step_rad] * 3)
        self.finished = False
        self.success: bool | None = None
        self._saved = None
        if os.isatty(self.fd):
            import termios
            import tty

            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def _read(self) -> str:
        chars = []
        while select.select([self.fd], [], [], 0)[0]:
            data = os.read(self.fd, 64)
            if not data:
                break
            chars.append(data.decode("utf-8", errors="ignore"))
        return "".join(chars)

    def action(self, now_s: float) -> np.ndarray:
        a = np.zeros(6)
        for ch in self._read():
            if ch in ("\n", "\r"):
                self.finished, self.success = True, True
            elif ch == "n":
                self.finished, self.success = True, False
            elif ch.lower() in KEYMAP:
                axis, sign = KEYMAP[ch.lower()]
                a[axis] += sign * self.step[axis]
        return a

    def close(self) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


class SpaceMouseTeleop:
    """A 3Dconnexion SpaceMouse through pyspacemouse: deflection in [-1, 1] per axis times the
    maximum speed per tick. Left button: done (success); right button: done (failure)."""

    def __init__(
        self, *, max_step_m: float = 0.006, max_step_rad: float = 0.03, deadband: float = 0.05
    ) -> None:
        try:
            import pyspacemouse
        except ImportError as exc:
            raise RuntimeError(
                "SpaceMouseTeleop needs pyspacemouse (pip install pyspacemouse)"
            ) from exc
        if not pyspacemouse.open():
            raise RuntimeError("no SpaceMouse found (check the USB connection and permissions)")
        self._dev = pyspacemouse
        self.scale = np.array([max_step_m] * 3 + [max_step_rad] * 3)
        self.deadband = float(deadband)
        self.finished = False
        self.success: bool | None = None

    def action(self, now_s: float) -> np.ndarray:
        s = self._dev.read()
        raw = np.array([s.y, -s.x, s.z, -s.roll, -s.pitch, -s.yaw], dtype=np.float64)
        raw[np.abs(raw) < self.deadband] = 0.0
        buttons = list(getattr(s, "buttons", []) or [])
        if buttons and buttons[0]:
            self.finished, self.success = True, True
        elif len(buttons) > 1 and buttons[1]:
            self.finished, self.success = True, False
        return np.clip(raw, -1, 1) * self.scale

    def close(self) -> None:
        close = getattr(self._dev, "close", None)
        if close is not None:
            close()


class ScriptedTeleop:
    """`fn(t) -> (6,)` from the first call's time; finished after `duration_s`."""

    def __init__(self, fn: Callable[[float], np.ndarray], duration_s: float) -> None:
        self.fn = fn
        self.duration_s = float(duration_s)
        self.finished = False
        self.success: bool | None = None
        self._t0: float | None = None

    def action(self, now_s: float) -> np.ndarray:
        if self._t0 is None:
            self._t0 = now_s
        t = now_s - self._t0
        if t >= self.duration_s - 1e-9:
            self.finished, self.success = True, True
        return np.asarray(self.fn(t), dtype=np.float64)

    def close(self) -> None:
        pass


def make_teleop(name: str) -> TeleopSource:
    if name == "keyboard":
        return KeyboardTeleop()
    if name == "spacemouse":
        return SpaceMouseTeleop()
    raise ValueError(f"teleop must be 'keyboard' or 'spacemouse', got {name!r}")
