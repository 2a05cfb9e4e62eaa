"""The MuJoCo simulator behind the client's interfaces: franky-sim's FR3 model with its hand,
contact-rich tasks with hidden geometry, synthesised contact audio, a rendered camera,
scripted experts. Submodules import MuJoCo; this package itself stays light (the `ht` command
imports `client.sim.cli` to register its subcommands)."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported: make that the off-screen OSMesa
# (Debian libosmesa6) unless the user chose another (egl on a GPU machine).
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__all__ = ["SimArm", "SimClock", "SimSensors", "make_task"]


def __getattr__(name: str):
    if name in ("SimArm", "SimClock", "SimSensors"):
        from client.sim import arm

        return getattr(arm, name)
    if name == "make_task":
        from client.sim.tasks import make_task

        return make_task
    raise AttributeError(f"module 'client.sim' has no attribute {name!r}")
