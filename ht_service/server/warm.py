"""Keep the CPUs warm while robots stream: idle-priority spinner threads (``HT_KEEP_WARM``).

A server for one robot computes in bursts (an encoder pass every 33-67 ms) and idles in
between. On the virtual machines this project runs on, a core that has idled for a few tens of
milliseconds runs the next burst about twice as slowly; a thread that keeps computing at idle
priority (Linux ``SCHED_IDLE``: any other runnable thread preempts it) removes most of that.
The threads are native (``ht_service._native.NativeKeepWarm``, Rust): they never hold the GIL.

Modes: ``sessions`` (the default) runs one spinner per CPU while at least one streaming session
is open; ``always`` from start-up to shutdown; ``off`` never. The cost is power and a CPU meter
that reads 100 % while they run; the CPU time they take is time nothing else wanted.
``python -m ht_service.bench serve`` measures the effect side by side.
"""

from __future__ import annotations

import logging
import os
import threading
from typing import Any

__all__ = ["KEEP_WARM_MODES", "KeepWarm"]

KEEP_WARM_MODES = ("off", "sessions", "always")
log = logging.getLogger("ht_service")


class KeepWarm:
    """Reference-counted spinners: :meth:`acquire` per open session, :meth:`release` when it
    ends. A platform that cannot run them (no ``SCHED_IDLE``) is logged once and serving goes
    on without them."""

    def __init__(self, mode: str, threads: int | None = None, gauge: Any = None) -> None:
        if mode not in KEEP_WARM_MODES:
            raise ValueError(f"keep-warm mode must be one of {KEEP_WARM_MODES}, got {mode!r}")
        self.mode = mode
        self.n_threads = int(threads) if threads else max(1, os.cpu_count() or 1)
        self._gauge = gauge
        self._lock = threading.Lock()
        self._users = 0
        self._native: Any = None
        self.unavailable: str | None = None  # why the spinners could not start, if they could not

    @property
    def running(self) -> int:
        """Spinner threads running now."""
        native = self._native  # read once: another thread may be turning them off
        return 0 if native is None else int(native.threads)

    @property
    def rounds(self) -> int:
        """Rounds of work the running spinners have done (0 when off)."""
        native = self._native
        return 0 if native is None else int(native.rounds)

    def _set(self, on: bool) -> None:
        if on and self._native is None and self.unavailable is None:
            from ht_service._native import NativeKeepWarm

            try:
                self._native = NativeKeepWarm(self.n_threads)
                log.info("keep-warm: %d idle-priority spinner threads on", self.n_threads)
            except ValueError as exc:
                self.unavailable = str(exc)
                log.warning("keep-warm is unavailable here, serving without it: %s", exc)
        elif not on and self._native is not None:
            self._native.stop()
            self._native = None
            log.info("keep-warm: spinner threads off")
        if self._gauge is not None:
            self._gauge.set(self.running)

    def start(self) -> None:
        """Server start-up: ``always`` turns the spinners on."""
        with self._lock:
            if self.mode == "always":
                self._set(True)

    def acquire(self) -> None:
        """A streaming session opened."""
        with self._lock:
            self._users += 1
            if self.mode == "sessions" and self._users == 1:
                self._set(True)

    def release(self) -> None:
        """A streaming session ended."""
        with self._lock:
            self._users = max(0, self._users - 1)
            if self.mode == "sessions" and self._users == 0:
                self._set(False)

    def shutdown(self) -> None:
        with self._lock:
            self._users = 0
            self._set(False)
