"""The simulator in closed loop with the real service: `ht_service` under uvicorn on
127.0.0.1 serving a real ONNX bundle, driven through the client's streaming client, executor
and safety layer (`ht sim eval`'s code path). Killing the server mid-episode makes the watchdog
hold the simulated arm within one control period of its deadline, and the client reconnects
and the arm moves again when the server returns."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported
pytest.importorskip("mujoco")

from live_service import Uvicorn, default_or_tiny_bundle, free_port

from client.sim.evaluate import bundle_default_h, run_policy_episode, stream_url
from client.sim.tasks import make_task

RENDER = (48, 64)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path | None:
    return default_or_tiny_bundle(tmp_path_factory, seed=3)


def test_stream_url_forms():
    assert stream_url("http://127.0.0.1:8000") == "ws://127.0.0.1:8000/v1/stream"
    assert stream_url("https://h/") == "wss://h/v1/stream"
    assert stream_url("ws://h:1/v1/stream") == "ws://h:1/v1/stream"
    with pytest.raises(ValueError, match="server"):
        stream_url("127.0.0.1:8000")


def test_closed_loop_episode_through_the_real_service_completes(bundle, tmp_path):
    srv = Uvicorn(bundle, free_port()).start()
    task = make_task("spatula", render_size=RENDER)
    try:
        r = run_policy_episode(
            task, 0, "test", srv.url, duration_s=2.0, out_path=tmp_path / "rollout.h5"
        )
    finally:
        srv.stop()
        task.close()
    m = r.metrics
    assert r.steps == 61  # 2 s at 30 Hz, both ends included
    assert m["executed"] >= 50 and m["requests"] >= 20 and m["stale_replies"] == 0
    assert m["latency_p50_s"] is not None
    assert 0.0 <= r.reward <= 1.0 and isinstance(r.success, bool)
    assert len(task.arm.command_times) >= 40  # the arm really was driven
    json.dumps(r.to_dict())  # the report is JSON-able
    from ht_service.episodes import validate_folder

    (summary,) = validate_folder(tmp_path)
    assert summary.ok and summary.n_frames >= 55, summary


def test_server_killed_mid_episode_watchdog_holds_then_client_reconnects(bundle):
    srv = Uvicorn(bundle, free_port()).start()
    task = make_task("spoon", render_size=RENDER)
    events: dict = {}

    def on_tick(info) -> None:
        nonlocal srv
        t = info.time_s
        if "killed" not in events and t >= 1.0:
            srv.stop()
            events["killed"] = t
        elif "killed" in events and "restarted" not in events and t >= events["killed"] + 0.5:
            srv = Uvicorn(bundle, srv.port).start()
            events["restarted"] = t

    try:
        r = run_policy_episode(
            task,
            1,
            "train",
            srv.url,
            duration_s=4.0,
            on_tick=on_tick,
            executor_kwargs={"sync_timeout_s": 0.3, "request_timeout_s": 0.3},
            stream_kwargs={"backoff_initial_s": 0.05, "backoff_max_s": 0.2},
        )
    finally:
        with contextlib.suppress(Exception):
            srv.stop()
        task.close()
    arm = task.arm
    killed, restarted = events["killed"], events["restarted"]
    period = 1 / 30
    # The watchdog: the first hold after the last command issued before the kill comes no
    # later than one control period after that command's deadline (command time + period).
    last_cmd = max(t for t in arm.command_times if t <= killed + 0.5)
    holds = [t for t in arm.hold_times if t > last_cmd]
    assert holds, "the watchdog never held the arm"
    # (the simulated arm logs times on the 2 ms physics grid: up to one step after the tick)
    assert holds[0] - (last_cmd + period) <= period + 0.002 + 1e-9
    assert r.metrics["safety_interventions"].get("watchdog", 0) >= 1
    # Reconnected: a second connection, and the arm is commanded again after the restart.
    assert r.metrics["connects"] == 2
    assert any(t > restarted for t in arm.command_times), "no commands after the restart"


def test_ht_sim_eval_reports_success_and_reward_per_setting(bundle, tmp_path, capsys):
    from ht_service.cli import main

    srv = Uvicorn(bundle, free_port()).start()
    try:
        out = tmp_path / "report.json"
        rc = main(
            ["sim", "eval", "--task", "spoon", "--server", srv.url, "-n", "1",
             "--settings", "train,test", "--render", "48x64", "--duration", "0.5",
             "--out", str(out)]
        )  # fmt: skip
    finally:
        srv.stop()
    assert rc == 0
    report = json.loads(out.read_text())
    assert set(report["per_setting"]) == {"train", "test"}
    for s in report["per_setting"].values():
        assert s["episodes"] == 1 and 0.0 <= s["success_rate"] <= 1.0
        assert len(s["success_ci95"]) == 2 and 0.0 <= s["mean_reward"] <= 1.0
    assert [e["setting"] for e in report["episodes"]] == ["train", "test"]
    assert report["h"] == _manifest(bundle)["default_h"]  # no --h: the bundle's own
    assert all(e["metrics"]["executed"] > 5 for e in report["episodes"])
    printed = json.loads(capsys.readouterr().out)
    assert printed["per_setting"] == report["per_setting"]


def _manifest(bundle: Path | None) -> dict:
    from ht_service.bundle import DEFAULT_BUNDLE_DIR

    return json.loads((Path(bundle or DEFAULT_BUNDLE_DIR) / "manifest.json").read_text())


def test_default_h_comes_from_the_served_bundle_and_a_dead_server_is_named(bundle):
    srv = Uvicorn(bundle, free_port()).start()
    try:
        manifest = _manifest(bundle)
        assert bundle_default_h(srv.url) == manifest["default_h"]
        assert bundle_default_h(srv.url.replace("http://", "ws://")) == manifest["default_h"]
    finally:
        srv.stop()
    with pytest.raises(RuntimeError, match=r"could not read default_h from http://127\.0\.0\.1"):
        bundle_default_h(srv.url, timeout_s=2.0)


def test_client_sim_never_imports_torch():
    import subprocess
    import sys

    code = (
        "import sys; import client.sim.cli, client.sim.tasks, client.sim.evaluate, "
        "client.sim.expert, client.sim.runner; assert 'torch' not in sys.modules, 'torch'"
    )
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, timeout=60)
