"""Teleoperation sources and the status line."""

from __future__ import annotations

import os

import numpy as np
import pytest

from client.arms.kinematic import KinematicArm
from client.clocks import ManualClock
from client.executor import ExecutorStats
from client.runner import StatusLine
from client.safety import SafetyLayer
from client.teleop import KeyboardTeleop, ScriptedTeleop, make_teleop


def test_keyboard_reads_keys_without_blocking() -> None:
    r, w = os.pipe()
    try:
        kb = KeyboardTeleop(r, step_m=0.004, step_rad=0.02)
        np.testing.assert_array_equal(kb.action(0.0), np.zeros(6))  # nothing typed: no wait
        os.write(w, b"wwaQ")
        np.testing.assert_allclose(kb.action(0.1), [0.008, 0.004, 0, 0, 0, 0.02])
        assert not kb.finished
        os.write(w, b"n")
        kb.action(0.2)
        assert kb.finished and kb.success is False
        kb.close()
    finally:
        os.close(r)
        os.close(w)


def test_scripted_teleop_and_factory() -> None:
    tele = ScriptedTeleop(lambda t: np.array([t, 0, 0, 0, 0, 0]), duration_s=0.1)
    assert tele.action(5.0)[0] == 0.0
    assert tele.action(5.05)[0] == pytest.approx(0.05) and not tele.finished
    tele.action(5.1)
    assert tele.finished and tele.success is True
    with pytest.raises(ValueError, match="teleop"):
        make_teleop("joystick")


class _Out:
    def __init__(self) -> None:
        self.text = ""

    def write(self, s: str) -> None:
        self.text += s

    def flush(self) -> None:
        pass


def test_status_line_shows_rate_latency_drops_and_interventions() -> None:
    clock = ManualClock()
    safety = SafetyLayer(KinematicArm(clock), clock)
    safety.step(np.array([0.05, 0, 0, 0, 0, 0]))  # clamped
    stats = ExecutorStats(executed=12, dropped_due=3, dropped_late=1, stale_replies=2)
    for k in range(31):
        stats.tick_times_s.append(k / 30)
    stats.latencies_s.extend([0.02, 0.03, 0.04])
    text = StatusLine.format(1.0, stats, safety)
    assert "30.0 Hz" in text and "lat   30/  39 ms" in text  # p50 / p95
    assert "exec 12" in text and "dropped 4" in text and "stale 2" in text
    assert "safety 2 (step_translation 1, joint_velocity 1)" in text
    out = _Out()
    line = StatusLine(out, interval_s=10.0)
    line.update("a")
    line.update("b")  # within the interval: not printed
    assert out.text == "a\n" and line.last_text == "b"
