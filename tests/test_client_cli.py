"""`ht-client` end to end: a policy run on the ideal arm with replayed sensors against a real
WebSocket server on 127.0.0.1, recorded to an episode file; a keyboard-teleoperated recording
through a pipe in a subprocess; a clear failure when no server answers."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from client.cli import main
from ht_service.episodes import EpisodeReader, validate_folder
from ht_service.imaging import encode_jpeg

sys.path.insert(0, str(Path(__file__).parent))
from test_client_stream import ProtocolServer  # noqa: E402

from ht_service.episodes import EpisodeWriter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RATE = 32000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _episode(path: Path, seconds: float = 3.0) -> Path:
    block = 1067
    n = int(seconds * RATE / block)
    audio = (np.arange(n * block * 4) % 4000).astype(np.uint16).reshape(-1, 4)
    jpeg = encode_jpeg(np.full((48, 64, 3), 80, np.uint8))
    with EpisodeWriter(
        path, task="t", setting="train", audio_rate_hz=RATE, audio_channels=4, audio_dtype="uint16"
    ) as w:
        for k in range(n):
            w.add_audio(audio[k * block : (k + 1) * block], k * block, k * block / RATE)
        for k in range(int(seconds * 30)):
            w.add_frame(jpeg, k / 30)
        w.add_step(0.0, np.eye(4), np.zeros(6))
        w.finish(success=True)
    return path


def test_run_streams_replayed_sensors_executes_chunks_and_records(tmp_path: Path) -> None:
    ep = _episode(tmp_path / "src.h5")
    server = ProtocolServer(_free_port()).start()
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
        assert r.meta["complete"] and 29 <= r.n_steps <= 33
        executed = r.actions[r.actions_recorded]
        assert len(executed) >= 20
        # Each executed action is a chunk's tagged dx (request id * 1e-4), after the safety layer.
        ids = np.round(executed[:, 0] / 1e-4).astype(int)
        assert set(ids) <= set(session["acts"])
        np.testing.assert_allclose(executed[:, 0], ids * 1e-4, atol=2e-6)
        assert r.n_audio_samples > 0.8 * RATE and r.n_frames >= 25
        assert r.meta["metadata"]["source"] == "ht-client run"


def test_run_without_a_server_fails_clearly(tmp_path: Path, capsys) -> None:
    rc = main(
        [
            "run",
            "--arm",
            "kinematic",
            "--server",
            f"ws://127.0.0.1:{_free_port()}/v1/stream",
            "--connect-timeout",
            "0.5",
            "--quiet",
        ]
    )
    assert rc == 2
    assert "cannot reach the policy server" in capsys.readouterr().err


def test_record_with_keyboard_teleop_writes_a_valid_episode(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "client.cli", "record", "--teleop", "keyboard", "--arm",
         "kinematic", "--out", str(tmp_path), "--name", "demo.h5", "--duration", "5", "--quiet"],
        input=b"ww", capture_output=True, env=env, timeout=60, cwd=ROOT,
    )  # fmt: skip
    # stdin closed after "ww" without Enter: the run ends at --duration... too slow; so the
    # keys and Enter are sent together in the next test. Here: the duration path.
    assert proc.returncode == 0, proc.stderr.decode()
    [summary] = validate_folder(tmp_path)
    assert summary.ok, summary.error
    with EpisodeReader(tmp_path / "demo.h5") as r:
        assert r.meta["success"] is None
        assert r.meta["metadata"]["teleop"] == "keyboard"
        moved = r.ee_poses[-1][:3, 3] - r.ee_poses[0][:3, 3]
        assert moved[0] == pytest.approx(0.008, abs=1e-3)  # 2 key steps of 4 mm


def test_record_ends_on_enter_with_success(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "client.cli", "record", "--teleop", "keyboard", "--arm",
         "kinematic", "--out", str(tmp_path), "--name", "demo.h5", "--duration", "20", "--quiet"],
        input=b"r\n", capture_output=True, env=env, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()
    with EpisodeReader(tmp_path / "demo.h5") as r:
        assert r.meta["success"] is True and r.n_steps <= 3
        assert r.ee_poses[-1][2, 3] - r.ee_poses[0][2, 3] == pytest.approx(0.004, abs=5e-4)
