"""Pose arithmetic for the 6-D delta end-effector actions (numpy only).

One convention, used by training, serving, the robot client and the simulator alike:

* A pose is a (4, 4) homogeneous transform base -> end effector, translations in metres.
* An action is ``(dx, dy, dz, droll, dpitch, dyaw)``. The translation delta is in the base frame:
  ``p_next = p_prev + (dx, dy, dz)``. The rotation delta is extrinsic XYZ Euler angles in radians,
  applied in the base frame (left-multiplied):
  ``R_next = Rz(dyaw) @ Ry(dpitch) @ Rx(droll) @ R_prev``.

Why base frame: a demonstration recorded on one arm then means the same motion on another arm with
a different tool orientation, and the safety clamp (per-step metres/radians) bounds the same
quantities the policy predicts. All functions accept leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "apply_delta",
    "euler_to_matrix",
    "matrix_to_euler",
    "pose_delta",
    "pose_deltas_from_poses",
]


def _check_poses(name: str, value: np.ndarray) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """(..., 3) (roll, pitch, yaw) -> (..., 3, 3) rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    e = np.asarray(euler, dtype=np.float64)
    if e.shape[-1:] != (3,):
        raise ValueError(f"euler must have shape (..., 3), got {e.shape}")
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    r = np.empty((*e.shape[:-1], 3, 3), dtype=np.float64)
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def matrix_to_euler(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 3) (roll, pitch, yaw), inverse of :func:`euler_to_matrix`.

    Pitch is in [-pi/2, pi/2]; at the gimbal lock (|pitch| = pi/2) roll is set to 0.
    """
    r = np.asarray(rot, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rot must have shape (..., 3, 3), got {r.shape}")
    sp = np.clip(-r[..., 2, 0], -1.0, 1.0)
    pitch = np.arcsin(sp)
    cp = np.sqrt(r[..., 2, 1] ** 2 + r[..., 2, 2] ** 2)
    locked = cp < 1e-9
    roll = np.where(locked, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    yaw = np.where(
        locked,
        np.arctan2(-r[..., 0, 1], r[..., 1, 1]),
        np.arctan2(r[..., 1, 0], r[..., 0, 0]),
    )
    return np.stack([roll, pitch, yaw], axis=-1)


def pose_delta(t_prev: np.ndarray, t_next: np.ndarray) -> np.ndarray:
    """The action that takes pose ``t_prev`` to ``t_next``: (..., 6) float64, see module doc."""
    a = _check_poses("t_prev", t_prev)
    b = _check_poses("t_next", t_next)
    dp = b[..., :3, 3] - a[..., :3, 3]
    r_delta = b[..., :3, :3] @ np.swapaxes(a[..., :3, :3], -1, -2)
    return np.concatenate([dp, matrix_to_euler(r_delta)], axis=-1)


def apply_delta(t: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Pose after executing action ``delta`` (..., 6) from pose ``t`` (..., 4, 4)."""
    pose = _check_poses("t", t)
    d = np.asarray(delta, dtype=np.float64)
    if d.shape[-1:] != (6,):
        raise ValueError(f"delta must have shape (..., 6), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"delta contains non-finite values: {d.tolist()!r}")
    out = np.array(np.broadcast_to(pose, np.broadcast_shapes(pose.shape, (*d.shape[:-1], 4, 4))))
    out[..., :3, 3] = out[..., :3, 3] + d[..., :3]
    out[..., :3, :3] = euler_to_matrix(d[..., 3:]) @ out[..., :3, :3]
    return out


def pose_deltas_from_poses(poses: np.ndarray) -> np.ndarray:
    """Per-step actions (T, 6) from a pose sequence (T, 4, 4): action t moves pose t to t+1.

    The last step has no successor; its action is zero (hold), which is what a recorded
    demonstration does once it ends.
    """
    p = _check_poses("poses", poses)
    if p.ndim != 3:
        raise ValueError(f"poses must have shape (T, 4, 4), got {p.shape}")
    out = np.zeros((p.shape[0], 6), dtype=np.float64)
    if p.shape[0] > 1:
        out[:-1] = pose_delta(p[:-1], p[1:])
    return out
