"""`ht-client` end to end: a policy run on the ideal arm with replayed sensors against a real
WebSocket server on 127.0.0.1, recorded to an episode file; a keyboard-teleoperated recording
through a pipe in a subprocess; a clear failure when no server answers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from client.cli import main
from ht_service.episodes import EpisodeReader, validate_folder
from ht_service.imaging import encode_jpeg

sys.path.insert(0, str(Path(__file__).parent))
from live_service import free_port
from test_client_stream import ProtocolServer

from ht_service.episodes import EpisodeWriter

ROOT = Path(__file__).resolve().parents[1]
RATE = 32000


def _keyboard_record(out: Path, duration_s: str) -> list[str]:
    """`ht-client record` with keyboard teleop on the ideal arm, to ``out/demo.h5``."""
    return [sys.executable, "-m", "client.cli", "record", "--teleop", "keyboard", "--arm",
            "kinematic", "--out", str(out), "--name", "demo.h5", "--duration", duration_s,
            "--quiet"]  # fmt: skip


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _record_with_keys(out: Path, duration_s: str, keys: bytes) -> subprocess.CompletedProcess:
    """The keyboard recording in a subprocess, ``keys`` piped to its stdin."""
    return subprocess.run(
        _keyboard_record(out, duration_s), input=keys, capture_output=True, env=_env(),
        timeout=60, cwd=ROOT,
    )  # fmt: skip


def _episode(path: Path, seconds: float = 3.0, mic_latency_s: float = 0.0) -> Path:
    block = 1067
    n = int(seconds * RATE / block)
    audio = (np.arange(n * block * 4) % 4000).astype(np.uint16).reshape(-1, 4)
    jpeg = encode_jpeg(np.full((48, 64, 3), 80, np.uint8))
    with EpisodeWriter(
        path, task="t", setting="train", audio_rate_hz=RATE, audio_channels=4,
        audio_dtype="uint16", mic_latency_s=mic_latency_s,
        metadata={"adc_bias": 2050.0, "adc_scale": 2300.0},
    ) as w:  # fmt: skip
        for k in range(n):
            w.add_audio(audio[k * block : (k + 1) * block], k * block, k * block / RATE)
        for k in range(int(seconds * 30)):
            w.add_frame(jpeg, k / 30)
        w.add_step(0.0, np.eye(4), np.zeros(6))
        w.finish(success=True)
    return path


def test_run_streams_replayed_sensors_executes_chunks_and_records(tmp_path: Path) -> None:
    ep = _episode(tmp_path / "src.h5", mic_latency_s=0.04)
    server = ProtocolServer(free_port()).start()
    out = tmp_path / "run.h5"
    try:
        rc = main(
            [
                "run",
                "--arm",
                "kinematic",
                "--replay",
                str(ep),
                "--duration",
                "1.0",
                "--server",
                f"ws://127.0.0.1:{server.port}/v1/stream",
                "--record",
                str(out),
                "--quiet",
            ]
        )
    finally:
        server.kill()
    assert rc == 0
    session = server.sessions[0]
    assert (session["hello"]["audio_dtype"], session["hello"]["audio_channels"]) == ("uint16", 4)
    assert len(session["acts"]) >= 5 and len(session["frames"]) >= 25
    with EpisodeReader(out) as r:
        assert r.meta["complete"] and 20 <= r.n_steps <= 31  # fewer if a loaded machine skips ticks
        executed = r.actions[r.actions_recorded]
        assert len(executed) >= 10
        # Each executed action is a chunk's tagged dx (request id * 1e-4), after the safety layer.
        ids = np.round(executed[:, 0] / 1e-4).astype(int)
        assert set(ids) <= set(session["acts"])
        np.testing.assert_allclose(executed[:, 0], ids * 1e-4, atol=2e-6)
        assert r.n_audio_samples > 0.8 * RATE and r.n_frames >= 25
        assert r.meta["metadata"]["source"] == "ht-client run"
        # the replayed rig's calibration travels into the new recording (training uses both)
        assert r.meta["mic_latency_s"] == 0.04
        md = r.meta["metadata"]
        assert (md["adc_bias"], md["adc_scale"]) == (2050.0, 2300.0)
        assert r.meta["metadata"]["safety"]["max_step_translation_m"] == 0.01


def test_run_without_a_server_fails_clearly(tmp_path: Path, capsys) -> None:
    rc = main(
        [
            "run",
            "--arm",
            "kinematic",
            "--server",
            f"ws://127.0.0.1:{free_port()}/v1/stream",
            "--connect-timeout",
            "0.5",
            "--quiet",
        ]
    )
    assert rc == 2
    assert "cannot reach the policy server" in capsys.readouterr().err


def test_record_with_keyboard_teleop_writes_a_valid_episode(tmp_path: Path) -> None:
    proc = _record_with_keys(tmp_path, duration_s="1", keys=b"ww")
    # No Enter: the recording ends at --duration, with success unknown.
    assert proc.returncode == 0, proc.stderr.decode()
    [summary] = validate_folder(tmp_path)
    assert summary.ok, summary.error
    with EpisodeReader(tmp_path / "demo.h5") as r:
        assert r.meta["success"] is None
        assert r.meta["metadata"]["teleop"] == "keyboard"
        assert 29 <= r.n_steps <= 32
        moved = r.ee_poses[-1][:3, 3] - r.ee_poses[0][:3, 3]
        # Two key steps of 4 mm arrive in one tick: the safety layer's speed limits cut the
        # 8 mm step, and the recorded actions are what was executed, not what was asked.
        assert 0.004 < moved[0] <= 0.0084
        np.testing.assert_allclose(r.actions[r.actions_recorded].sum(axis=0)[:3], moved, atol=1e-4)


def test_record_ends_on_enter_with_success(tmp_path: Path) -> None:
    proc = _record_with_keys(tmp_path, duration_s="20", keys=b"r\n")
    assert proc.returncode == 0, proc.stderr.decode()
    with EpisodeReader(tmp_path / "demo.h5") as r:
        # "r" and Enter arrive in the first tick: one step up, then the demonstration ends.
        assert r.meta["success"] is True and r.n_steps == 1
        np.testing.assert_allclose(r.actions[0], [0, 0, 0.004, 0, 0, 0], atol=1e-5)


def test_sigterm_during_a_recording_keeps_the_episode(tmp_path: Path) -> None:
    import signal
    import time

    proc = subprocess.Popen(
        _keyboard_record(tmp_path, duration_s="30"),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), cwd=ROOT,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "demo.h5.partial").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    assert not (tmp_path / "demo.h5.partial").exists()
    with EpisodeReader(tmp_path / "demo.h5") as r:
        assert r.meta["complete"] and r.meta["success"] is None and r.n_steps >= 5
