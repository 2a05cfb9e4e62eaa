"""Suite-wide set-up: MuJoCo chooses its OpenGL backend when it is first imported, so the
off-screen CPU backend is selected here, before any test module can import mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
