"""The robot side never imports torch (architecture rule): checked in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = [
    "client.cli", "client.stream", "client.executor", "client.safety", "client.kinematics",
    "client.runner", "client.teleop", "client.clocks", "client.sources", "client.sources.audio",
    "client.sources.camera", "client.sources.replay", "client.arms.kinematic",
    "client.arms.franka",
]  # fmt: skip


def test_client_modules_do_not_import_torch() -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {MODULES!r}: importlib.import_module(m)\n"
        "import client.cli as c; c.build_parser()\n"
        "bad = [m for m in ('torch', 'onnxruntime', 'fastapi') if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_cli_help_lists_the_commands() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "client.cli", "--help"], cwd=ROOT, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0
    for word in ("run", "record", "devices"):
        assert word in proc.stdout
