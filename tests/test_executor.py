"""Quasi open-loop executor on an exact clock: which action runs at which tick, drops, stale
replies, the horizon warning and the watchdog. Real safety layer, real (ideal) arm."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from client.arms.kinematic import KinematicArm
from client.clocks import ManualClock
from client.executor import ActionChunk, Executor, LocalPolicy, bridge_horizon, min_horizon
from client.safety import SafetyLayer

DT = 1 / 30


OBS_TIMES: dict[int, float] = {}  # request id -> observation time, of the latest _setup


def _tagged_policy(horizon: int):
    """Chunk k's action i is tagged so executed actions can be traced: dx = 1e-4 * k,
    dy = 1e-5 * i (small, so the safety layer passes them unchanged)."""
    counter = {"k": 0}
    OBS_TIMES.clear()

    def fn(t_obs: float) -> np.ndarray:
        counter["k"] += 1
        OBS_TIMES[counter["k"]] = t_obs
        a = np.zeros((horizon, 6))
        a[:, 0] = 1e-4 * counter["k"]
        a[:, 1] = 1e-5 * np.arange(horizon)
        return a

    return fn


def _assert_on_schedule(infos) -> None:
    """Every executed action i of a chunk observed at t_obs ran at the tick t_obs + i dt: the
    step it was trained for (the dataset's target i for step t is action t + i)."""
    ran = [i for i in infos if i.request_id is not None]
    assert ran
    for info in ran:
        t_obs = OBS_TIMES[info.request_id]
        assert info.time_s == pytest.approx(t_obs + info.action_index * DT)


def _setup(latency_s: float, horizon: int = 8, h: int = 2, **kw):
    clock = ManualClock()
    arm = KinematicArm(clock)
    safety = SafetyLayer(arm, clock)
    policy = LocalPolicy(_tagged_policy(horizon), clock, latency_s=latency_s)
    infos = []
    ex = Executor(safety, policy, clock, h=h, on_tick=infos.append, **kw)
    return ex, arm, clock, policy, infos


def _trace(infos) -> list[tuple[int, int] | None]:
    return [None if i.request_id is None else (i.request_id, i.action_index) for i in infos]


def test_min_horizon() -> None:
    assert min_horizon(2, 0.0, DT) == 3  # even an instant reply is used from the next tick
    assert min_horizon(2, DT, DT) == 3
    assert min_horizon(2, 0.1, DT) == 5
    assert min_horizon(2, 0.101, DT) == 6
    assert bridge_horizon(2, 0.0, DT) == 3 and bridge_horizon(2, DT, DT) == 3
    assert bridge_horizon(2, 0.1, DT) == 7  # the 100 ms schedule below uses index 6


def test_actions_run_at_the_step_they_were_trained_for() -> None:
    """Training's target i for the observation of step t is the action recorded at step t + i
    (commanded at that step's time, as every recorder does). So a chunk observed at t_obs must
    run its action i at the tick t_obs + i dt, not a tick later: a one-step lag would, e.g.,
    keep descending for one more step after the audio heard the contact."""
    clock = ManualClock()
    arm = KinematicArm(clock)

    def planned(t_obs: float) -> np.ndarray:  # action i carries the step index it is for
        a = np.zeros((8, 6))
        a[:, 0] = 1e-5 * (round(t_obs / DT) + np.arange(8))
        return a

    for latency in (0.0, 0.05, 0.1):
        infos: list = []
        ex = Executor(SafetyLayer(arm, clock), LocalPolicy(planned, clock, latency), clock,
                      on_tick=infos.append)  # fmt: skip
        t0 = clock.now()
        ex.run(max_ticks=20)
        ran = [i for i in infos if i.requested is not None]
        assert len(ran) >= 12
        for info in ran:
            step = round((info.time_s - t0) / DT)
            assert round(info.requested[0] / 1e-5) == step + round(t0 / DT), latency


def test_horizon_between_the_two_rules_runs_h_fresh_but_holds_between_chunks(caplog) -> None:
    ex, _arm, _, _, infos = _setup(latency_s=0.1, horizon=6)
    with caplog.at_level(logging.INFO, logger="client.executor"):
        stats = ex.run(max_ticks=12)
    assert not stats.horizon_short
    assert any("would bridge it" in r.message for r in caplog.records)
    # Chunk 1 runs 3, 4 (fresh) and 5 (bridging); tick 6 has nothing; chunk 2 arrives at 7.
    assert _trace(infos)[3:9] == [(1, 3), (1, 4), (1, 5), None, (2, 3), (2, 4)]
    _assert_on_schedule(infos)


def test_zero_latency_runs_h_fresh_actions_per_chunk() -> None:
    ex, _arm, _, _, infos = _setup(latency_s=0.0)
    stats = ex.run(max_ticks=9)
    # Tick 0 requests; each reply is used from the next tick, where its action 0 (for the
    # observation's own tick) has passed; its actions 1 and 2 then run back to back.
    assert _trace(infos) == [None, (1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2), (4, 1), (4, 2)]
    assert stats.dropped_due == 4 and stats.stale_replies == 0 and stats.starved_ticks == 0
    _assert_on_schedule(infos)
    # Every executed action reached the arm unchanged (tags visible in the commanded deltas).
    executed = [i for i in infos if i.action is not None]
    np.testing.assert_allclose(executed[2].action[:2], [2e-4, 1e-5], atol=1e-7)
    np.testing.assert_allclose(executed[3].action[:2], [2e-4, 2e-5], atol=1e-7)


def test_latency_drops_already_due_actions_and_bridges_with_the_old_chunk() -> None:
    # 100 ms = 3 control periods: on arrival, actions 0, 1 and 2 (for ticks 0, 1, 2) are late.
    ex, arm, _clock, _, infos = _setup(latency_s=0.1)
    stats = ex.run(max_ticks=15)
    trace = _trace(infos)
    assert trace[:3] == [None, None, None]
    # Chunk 1 arrives at tick 3 and runs action 3 (for tick 3); after 2 fresh actions (tick 4)
    # chunk 2 is requested at t = 4 dt and arrives at tick 7; ticks 5, 6 run chunk 1's 5 and 6.
    assert trace[3:11] == [(1, 3), (1, 4), (1, 5), (1, 6), (2, 3), (2, 4), (2, 5), (2, 6)]
    assert OBS_TIMES[2] == pytest.approx(4 * DT) and OBS_TIMES[3] == pytest.approx(8 * DT)
    _assert_on_schedule(infos)  # each action ran exactly at the tick t_obs + i dt
    assert stats.dropped_due == 3 * 3
    assert stats.starved_ticks == 0 and not stats.horizon_short
    assert ex.safety.interventions["watchdog"] == 0  # the arm never had to wait
    assert arm.holds == 1  # only the hold at the end of run()
    assert stats.latency_quantile_s(0.5) == pytest.approx(0.1)


def test_short_horizon_warns_starves_and_the_watchdog_holds(caplog) -> None:
    # 100 ms latency needs H >= 2 + 3 = 5; with H = 4 each chunk runs out two ticks early.
    ex, arm, _, _, infos = _setup(latency_s=0.1, horizon=4)
    with caplog.at_level(logging.WARNING, logger="client.executor"):
        stats = ex.run(max_ticks=40)
    assert stats.horizon_short
    assert any("too short for the measured latency" in r.message for r in caplog.records)
    # Chunk 1 arrives at tick 3 and has one fresh action left (3); chunk 2, asked for at once
    # (observed at tick 3), arrives at tick 6 with again only its action 3.
    assert _trace(infos)[3:10] == [(1, 3), None, None, (2, 3), None, None, (3, 3)]
    _assert_on_schedule(infos)
    assert stats.starved_ticks >= 2
    # Held at tick 4, one period after the last command (tick 3).
    assert ex.safety.interventions["watchdog"] >= 1 and arm.holds >= 1
    assert (
        infos[4].safety is None and ex.safety.interventions["watchdog"] == stats.starved_ticks // 2
    )


def test_watchdog_holds_one_period_after_the_last_action_when_replies_stop() -> None:
    ex, arm, _clock, policy, infos = _setup(latency_s=0.0, horizon=3)
    ex.run(max_ticks=4)  # chunk 1 runs (1,0), (1,1) and chunk 2 is requested at tick 2
    policy.latency_s = 100.0  # the server goes silent from chunk 3 on
    ex.run(max_ticks=6)
    trace = _trace(infos)
    last_exec = max(k for k, t in enumerate(trace) if t is not None)
    assert trace[last_exec] == (2, 2)  # chunk 2 was used to its end
    hold_ticks = [k for k, i in enumerate(infos) if i.safety is None and k > last_exec]
    assert arm.holds == 1 + 2  # the watchdog's, and one at the end of each run()
    # Deadline = last command + dt: the watchdog held at the very next tick.
    assert ex.safety.interventions["watchdog"] == 1
    assert hold_ticks[0] == last_exec + 1


def test_reply_for_an_older_request_is_never_executed() -> None:
    # Reply 1 takes 0.5 s; the executor re-asks after 0.3 s, gets reply 2 at 0.35 s, and
    # reply 1 arrives stale at 0.5 s.
    ex, _arm, _, policy, infos = _setup(latency_s=0.5, request_timeout_s=0.3)
    ex.run(max_ticks=1)
    policy.latency_s = 0.05
    stats = ex.run(max_ticks=40)
    ids = {i.request_id for i in infos if i.request_id is not None}
    assert 1 not in ids
    assert stats.stale_replies == 1 and stats.request_timeouts == 1
    assert 2 in ids


def test_reply_with_a_different_observation_time_is_dropped() -> None:
    clock = ManualClock()
    arm = KinematicArm(clock)

    class Liar(LocalPolicy):
        def poll(self):
            return [
                ActionChunk(c.request_id, c.observation_time_s + 0.5, c.actions)
                for c in super().poll()
            ]

    ex = Executor(SafetyLayer(arm, clock), Liar(_tagged_policy(8), clock), clock)
    stats = ex.run(max_ticks=5)
    assert stats.executed == 0 and stats.stale_replies >= 1


def test_a_late_loop_skips_ticks_and_their_actions() -> None:
    ex, _arm, clock, _, infos = _setup(latency_s=0.0)

    def before_tick(t: float) -> None:
        if len(infos) == 4:  # the 5th tick (t = 4 dt) takes 2.5 periods
            clock.advance(2.5 * DT)

    stats = ex.run(max_ticks=8, before_tick=before_tick)
    times = [round(i.time_s / DT, 6) for i in infos]
    assert times == [0, 1, 2, 3, 4, 6, 7, 8]
    # Tick 5 dt was skipped, not run late, and chunk 3 (observed at 4 dt, seen at 6 dt) lost
    # its actions for 4 dt and 5 dt; the schedule carried on on the grid.
    assert _trace(infos) == [None, (1, 1), (1, 2), (2, 1), (2, 2), (3, 2), (3, 3), (4, 1)]
    _assert_on_schedule(infos)
    # each chunk's action 0 (for its observation's own tick), and chunk 3's action 1
    assert stats.missed_ticks == 1 and stats.dropped_due == 4 + 1


def test_run_duration_and_control_dt_mismatch() -> None:
    ex, _, clock, _, infos = _setup(latency_s=0.0)
    ex.run(duration_s=1.0)
    assert len(infos) == 31  # t = 0, dt, ..., 30 dt
    assert clock.now() == pytest.approx(1.0)
    clock2 = ManualClock()
    arm2 = KinematicArm(clock2)
    ex2 = Executor(
        SafetyLayer(arm2, clock2), LocalPolicy(lambda t: np.zeros((8, 6)), clock2), clock2
    )

    class WrongDt(LocalPolicy):
        def poll(self):
            return [
                ActionChunk(c.request_id, c.observation_time_s, c.actions, 0.1)
                for c in super().poll()
            ]

    ex2.policy = WrongDt(lambda t: np.zeros((8, 6)), clock2)
    with pytest.raises(ValueError, match="control_dt_s"):
        ex2.run(max_ticks=3)


def test_bad_arguments() -> None:
    clock = ManualClock()
    arm = KinematicArm(clock)
    safety = SafetyLayer(arm, clock)
    policy = LocalPolicy(lambda t: np.zeros((8, 6)), clock)
    with pytest.raises(ValueError, match="h must be"):
        Executor(safety, policy, clock, h=0)
    with pytest.raises(ValueError, match="actions must have shape"):
        ActionChunk(1, 0.0, np.zeros((8, 5)))
