"""Franka Panda kinematics on the modified-DH model (numpy only).

One table serves every part that needs the arm's geometry: the IK that turns delta end-effector
actions into joint targets and the safety layer, for the Panda and the FR3 alike (the simulator's
FR3 model, franky-sim's fr3.xml, places its joints exactly as this table: tests/test_sim_fr3.py).
Numbers are libfranka's (libfranka's documentation; docs/client.md has the sources).

Convention (Craig's modified DH): the transform from frame i-1 to frame i is
``Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``, and each row of `PANDA_DH` holds
``(a, d, alpha)`` for joint i with a and alpha taken from the previous link, exactly as the
Franka documentation lists them. The flange is one more fixed row (a 0, d 0.107, alpha 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_JOINTS = 7

# (a [m], d [m], alpha [rad]) per joint, modified DH; then the flange.
PANDA_DH: np.ndarray = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
    ]
)
PANDA_FLANGE_DH: tuple[float, float, float] = (0.0, 0.107, 0.0)

# Panda joint limits and velocity limits, rad and rad/s (libfranka; docs/client.md has sources).
JOINT_LOWER: np.ndarray = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER: np.ndarray = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
JOINT_MID: np.ndarray = (JOINT_LOWER + JOINT_UPPER) / 2
JOINT_VELOCITY_LIMIT: np.ndarray = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
# libfranka's Cartesian limits (both robots): end-effector translation and rotation speed.
FRANKA_MAX_TRANSLATION_SPEED_M_S = 1.7
FRANKA_MAX_ROTATION_SPEED_RAD_S = 2.5


@dataclass(frozen=True)
class RobotModel:
    """One arm type's joint position and velocity limits. The FR3 shares the Panda's DH table
    (its own `O_T_EE` matches our FK, tests/test_arms.py) but has tighter position limits on
    J1, J4, J5, J6 and J7 and different velocity limits, so IK, the joint margins and the joint
    speed limits read them from here, never from the Panda constants directly."""

    name: str
    joint_lower: np.ndarray
    joint_upper: np.ndarray
    joint_velocity_limit: np.ndarray  # rad/s

    def __post_init__(self) -> None:
        for field_name in ("joint_lower", "joint_upper", "joint_velocity_limit"):
            arr = np.asarray(getattr(self, field_name), dtype=np.float64)
            if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{self.name}: {field_name} must be 7 finite values")
            arr.setflags(write=False)
            object.__setattr__(self, field_name, arr)
        if np.any(self.joint_lower >= self.joint_upper):
            raise ValueError(f"{self.name}: joint_lower must be below joint_upper")
        if np.any(self.joint_velocity_limit <= 0):
            raise ValueError(f"{self.name}: joint velocity limits must be positive")

    @property
    def joint_mid(self) -> np.ndarray:
        return (self.joint_lower + self.joint_upper) / 2

    def within_limits(self, q: np.ndarray, margin_rad: float = 0.0) -> bool:
        """Whether q lies inside this robot's joint limits shrunk by `margin_rad` each side."""
        q = _check_q(q)
        lo, hi = self.joint_lower + margin_rad, self.joint_upper - margin_rad
        return bool(np.all(q >= lo) and np.all(q <= hi))


PANDA = RobotModel("panda", JOINT_LOWER, JOINT_UPPER, JOINT_VELOCITY_LIMIT)
# Franka Research 3: Franka's "Limits for Franka Research 3" (control parameters documentation),
# the same position limits as franky-sim's fr3.xml.
FR3 = RobotModel(
    "fr3",
    np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
)
ROBOTS: dict[str, RobotModel] = {"panda": PANDA, "fr3": FR3}


def robot_model(name: str | RobotModel) -> RobotModel:
    """`"panda"` or `"fr3"` (or a RobotModel, returned as is)."""
    if isinstance(name, RobotModel):
        return name
    try:
        return ROBOTS[str(name).lower()]
    except KeyError:
        raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {name!r}") from None


# The usual "ready" pose: gripper pointing down in front of the robot, well inside the limits.
Q_NOMINAL: np.ndarray = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

# Flange -> tool centre point of the Franka Hand (10.34 cm along the flange z, rotated -45 deg
# about z so that the fingers line up with the base x axis at Q_NOMINAL).
FRANKA_HAND_TCP: np.ndarray = np.array(
    [
        [np.cos(-np.pi / 4), -np.sin(-np.pi / 4), 0.0, 0.0],
        [np.sin(-np.pi / 4), np.cos(-np.pi / 4), 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.1034],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _check_q(q: np.ndarray, name: str = "q") -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have shape (7,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    R = arr[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation part is not a proper rotation matrix")
    return arr


def _dh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    ct, st = np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def joint_frames(q: np.ndarray, tool: np.ndarray | None = None) -> list[np.ndarray]:
    """Base->frame transforms of joints 1..7 (each frame's z is its joint axis), then the
    flange (or the tool point when `tool` is given). Used by fk, the Jacobian and the
    simulator's model builder."""
    q = _check_q(q)
    frames = []
    T = np.eye(4)
    for i in range(N_JOINTS):
        a, d, alpha = PANDA_DH[i]
        T = T @ _dh(a, d, alpha, q[i])
        frames.append(T)
    a, d, alpha = PANDA_FLANGE_DH
    T = T @ _dh(a, d, alpha, 0.0)
    if tool is not None:
        T = T @ _check_pose(tool, "tool")
    frames.append(T)
    return frames


def fk(q: np.ndarray, tool: np.ndarray | None = None) -> np.ndarray:
    """Base->flange pose (4, 4), or base->tool when a flange->tool transform is given."""
    return joint_frames(q, tool)[-1]


def jacobian(q: np.ndarray, tool: np.ndarray | None = None) -> np.ndarray:
    """Geometric Jacobian (6, 7) of the flange (or tool) point in the base frame:
    rows 0..2 linear velocity, rows 3..5 angular velocity."""
    frames = joint_frames(q, tool)
    p_end = frames[-1][:3, 3]
    J = np.empty((6, N_JOINTS))
    for i in range(N_JOINTS):
        z = frames[i][:3, 2]
        p = frames[i][:3, 3]
        J[:3, i] = np.cross(z, p_end - p)
        J[3:, i] = z
    return J


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix; robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        B = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-12))
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return axis * theta
    return w * (theta / (2.0 * np.sin(theta)))


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad; Rodrigues), the inverse of
    `rotation_log`."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def pose_error(T_current: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """(6,) error taking current to target, in the base frame: position (m), rotation vector
    (rad) of R_target R_current^T."""
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T_current[:3, 3]
    e[3:] = rotation_log(T_target[:3, :3] @ T_current[:3, :3].T)
    return e


class IKError(RuntimeError):
    """IK did not reach the target within tolerance (unreachable, or blocked by a limit)."""


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    converged: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


def solve_ik(
    target: np.ndarray,
    q0: np.ndarray,
    *,
    tool: np.ndarray | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    position_tol_m: float = 1e-5,
    rotation_tol_rad: float = 1e-5,
    max_iterations: int = 300,
    damping: float = 1e-3,
    nullspace_gain: float = 0.05,
    max_step_rad: float = 0.2,
) -> IKResult:
    """Damped least squares IK from q0, kept inside [lower, upper] (defaults: the joint limits).

    Each iteration solves ``dq = J^T (J J^T + lambda^2 I)^-1 e`` with damping that shrinks as
    the error does, adds a pull towards mid-range projected into the Jacobian's null space (the
    Panda has one redundant degree of freedom; the pull keeps the elbow away from its limits),
    caps the step and clips to the limits. The last iterations run without the pull so the
    result meets the tolerance exactly. Never raises on failure: see `converged`."""
    T_target = _check_pose(target, "target")
    q = _check_q(q0, "q0").copy()
    lo = JOINT_LOWER if lower is None else _check_q(lower, "lower")
    hi = JOINT_UPPER if upper is None else _check_q(upper, "upper")
    if np.any(lo >= hi):
        raise ValueError(f"lower must be below upper, got lower={lo.tolist()} upper={hi.tolist()}")
    q = np.clip(q, lo, hi)
    mid = (lo + hi) / 2
    span = hi - lo
    e = pose_error(fk(q, tool), T_target)
    it = 0
    for it in range(1, max_iterations + 1):
        if np.linalg.norm(e[:3]) <= position_tol_m and np.linalg.norm(e[3:]) <= rotation_tol_rad:
            it -= 1
            break
        J_full = jacobian(q, tool)
        # Damping scales with the squared error (Levenberg-Marquardt after Sugihara): large
        # far away, where it keeps steps near singularities bounded, vanishing near the
        # solution, so convergence stays fast even where the Jacobian is nearly singular.
        lam2 = damping**2 + float(e @ e)
        # Near the target, drop the pull and polish: its second-order leak into the task
        # space would otherwise stall the error at ~0.1 mm.
        polishing = (
            np.linalg.norm(e[:3]) < 20 * position_tol_m
            and np.linalg.norm(e[3:]) < 20 * rotation_tol_rad
        )
        # Active set: a joint resting on a limit that the step would push further out is
        # taken out of the Jacobian, so the other joints do the work instead of stalling.
        locked = np.zeros(N_JOINTS, dtype=bool)
        for _ in range(3):
            J = J_full * ~locked
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            if nullspace_gain > 0 and not polishing:
                null = np.eye(N_JOINTS) - np.linalg.pinv(J, rcond=1e-6) @ J
                # Normalised by each joint's half range, so a joint near either end pulls hardest.
                dq += null @ (nullspace_gain * (mid - q) / (span / 2) * ~locked)
            pushing_out = ((q <= lo + 1e-9) & (dq < 0)) | ((q >= hi - 1e-9) & (dq > 0))
            if not np.any(pushing_out & ~locked):
                break
            locked |= pushing_out
        dq[locked] = 0.0
        peak = np.max(np.abs(dq))
        if peak > max_step_rad:
            dq *= max_step_rad / peak
        q = np.clip(q + dq, lo, hi)
        e = pose_error(fk(q, tool), T_target)
    pos_err = float(np.linalg.norm(e[:3]))
    rot_err = float(np.linalg.norm(e[3:]))
    return IKResult(
        q=q,
        converged=bool(pos_err <= position_tol_m and rot_err <= rotation_tol_rad),
        position_error_m=pos_err,
        rotation_error_rad=rot_err,
        iterations=it,
    )


def ik(
    target: np.ndarray, q0: np.ndarray, *, tool: np.ndarray | None = None, **kwargs
) -> np.ndarray:
    """Joint positions (7,) reaching `target` (base->flange, or base->tool with `tool`),
    starting from q0 and within the joint limits. Raises IKError when it cannot get there;
    keyword arguments go to `solve_ik`."""
    result = solve_ik(target, q0, tool=tool, **kwargs)
    if not result.converged:
        raise IKError(
            f"IK did not converge: position error {result.position_error_m * 1e3:.3f} mm, "
            f"rotation error {result.rotation_error_rad * 1e3:.3f} mrad "
            f"after {result.iterations} iterations"
        )
    return result.q


def within_limits(q: np.ndarray, margin_rad: float = 0.0, robot: RobotModel = PANDA) -> bool:
    """Whether q lies inside the robot's joint limits shrunk by `margin_rad` on each side."""
    return robot.within_limits(q, margin_rad)
