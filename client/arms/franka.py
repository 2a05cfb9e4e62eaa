"""A real Franka (Panda or FR3) through franky-control (import-guarded).

franky runs libfranka's 1 kHz loop in C++ and plans each motion with Ruckig, so the 30 Hz
targets from the safety layer become smooth, limit-respecting trajectories: each `command`
starts an asynchronous motion that seamlessly replaces the one still running.

Modes (what the arm executes of an `ArmTarget`):
- ``"joint"`` (default): a joint motion to `target.q`, the IK solution the safety layer checked
  against joint limits and speeds, so what was checked is exactly what runs;
- ``"cartesian"``: an absolute Cartesian motion to `target.ee_pose` (libfranka's own IK; straight
  lines in Cartesian space);
- ``"delta"``: a relative Cartesian motion (franky's end-effector frame), the base-frame delta
  re-expressed from the measured pose. Closest to how teleoperation drives an arm.

`dynamics_factor` scales franky's velocity, acceleration and jerk limits (0..1). It has to
allow the safety layer's speeds (joints at 0.25 of libfranka's limits, 0.25 m/s), so the default
is 0.3; lower it for a first run and the arm simply lags its targets (the safety layer's
tracking check then re-bases on the measured pose instead of winding the target up).

Errors: a reflex (collision, joint limit, discontinuity) surfaces as a franky exception on the
next `command`, `hold` or `state`, which makes the safety layer stop cleanly. `recover()` runs
libfranka's automatic error recovery; the constructor calls it when the arm starts in an error
state, and `ht-client` calls it between episodes, never mid-episode.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np

from client.interfaces import Arm, ArmState, ArmTarget, Clock

log = logging.getLogger(__name__)

MODES = ("joint", "cartesian", "delta")


def import_franky() -> Any:
    try:
        import franky
    except ImportError as exc:
        raise RuntimeError(
            "the Franka arm needs franky-control (pip install 'hearing-touch[franka]')"
        ) from exc
    return franky


class FrankaError(RuntimeError):
    """An error reported by the robot (reflex, lost connection) or a refused operation."""


class FrankaArm(Arm):
    def __init__(
        self,
        host: str,
        *,
        clock: Clock | None = None,
        mode: str = "joint",
        dynamics_factor: float = 0.3,
        control_rate_hz: float = 30.0,
        realtime: bool = True,
        recover_on_start: bool = True,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not 0 < dynamics_factor <= 1:
            raise ValueError(f"dynamics_factor must be in (0, 1], got {dynamics_factor}")
        if control_rate_hz <= 0:
            raise ValueError(f"control_rate_hz must be positive, got {control_rate_hz}")
        franky = import_franky()
        self._franky = franky
        self.mode = mode
        self.control_rate_hz = float(control_rate_hz)
        if clock is None:
            from client.clocks import WallClock

            clock = WallClock()
        self.clock = clock
        rt = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        try:
            self._robot = franky.Robot(host, realtime_config=rt)
        except Exception as exc:
            raise FrankaError(f"cannot connect to the Franka at {host!r}: {exc}") from exc
        self._robot.relative_dynamics_factor = float(dynamics_factor)
        self._lock = threading.Lock()
        self.stopped = False
        self.recoveries = 0
        if recover_on_start and self._robot.has_errors:
            self.recover()
        # flange -> end effector as configured on the robot (Desk's end-effector settings).
        self.tool = np.array(self._robot.state.F_T_EE.matrix, dtype=np.float64)

    @property
    def dynamics_factor(self) -> float:
        value = self._robot.relative_dynamics_factor
        return float(getattr(value, "velocity", value))

    # -- Arm --------------------------------------------------------------------------------

    def state(self) -> ArmState:
        with self._lock:
            try:
                joints = self._robot.current_joint_state
                pose = self._robot.current_cartesian_state.pose.end_effector_pose
            except Exception as exc:
                raise FrankaError(f"reading the robot state failed: {exc}") from exc
        return ArmState(
            time_s=self.clock.now(),
            q=np.array(joints.position, dtype=np.float64),
            dq=np.array(joints.velocity, dtype=np.float64),
            ee_pose=np.array(pose.matrix, dtype=np.float64),
        )

    def command(self, target: ArmTarget) -> None:
        with self._lock:
            if self.stopped:
                raise FrankaError("command() after stop()")
            self._raise_pending()
            motion = self._motion(target)
            try:
                self._robot.move(motion, asynchronous=True)
            except Exception as exc:
                raise FrankaError(f"the robot refused the motion: {exc}") from exc

    def hold(self) -> None:
        """Re-target the current pose with the same kind of motion (franky cannot switch the
        control signal type while moving), so the arm decelerates smoothly and stays."""
        with self._lock:
            if self.stopped:
                return
            self._raise_pending()
            f = self._franky
            try:
                if self.mode == "joint":
                    q = self._robot.current_joint_state.position
                    motion = f.JointMotion(f.JointState(q))
                else:
                    motion = f.CartesianMotion(self._robot.current_cartesian_state.pose)
                self._robot.move(motion, asynchronous=True)
            except Exception as exc:
                raise FrankaError(f"holding failed: {exc}") from exc

    def stop(self) -> None:
        with self._lock:
            if self.stopped:
                return
            self.stopped = True
            try:
                self._robot.stop()
                self._robot.join_motion(timeout=2.0)
            except Exception as exc:  # stopping must not raise: log and go on
                log.warning("franky stop: %r", exc)

    # -- extras -------------------------------------------------------------------------------

    def recover(self) -> bool:
        """libfranka's automatic error recovery (after a reflex). True when it succeeded."""
        with self._lock:
            try:
                ok = bool(self._robot.recover_from_errors())
            except Exception as exc:
                raise FrankaError(f"error recovery failed: {exc}") from exc
            self.recoveries += 1
            log.warning("franka: error recovery %s", "succeeded" if ok else "FAILED")
            if ok:
                self.stopped = False
            return ok

    @property
    def has_errors(self) -> bool:
        return bool(self._robot.has_errors)

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Block until the running motion ends (raising its error, if any)."""
        try:
            return bool(self._robot.join_motion(timeout=timeout_s))
        except Exception as exc:
            raise FrankaError(f"motion failed: {exc}") from exc

    def _raise_pending(self) -> None:
        try:
            self._robot.poll_motion()
        except Exception as exc:
            raise FrankaError(f"the last motion failed: {exc}") from exc

    def _motion(self, target: ArmTarget) -> Any:
        f = self._franky
        if self.mode == "joint":
            q = np.asarray(target.q, dtype=np.float64)
            if q.shape != (7,) or not np.all(np.isfinite(q)):
                raise ValueError(f"target.q must be 7 finite values, got {q!r}")
            return f.JointMotion(f.JointState(q.tolist()))
        pose = np.asarray(target.ee_pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError("target.ee_pose must be a finite (4, 4) transform")
        if self.mode == "cartesian":
            return f.CartesianMotion(f.Affine(pose))
        current = np.array(
            self._robot.current_cartesian_state.pose.end_effector_pose.matrix, dtype=np.float64
        )
        relative = np.linalg.inv(current) @ pose  # in franky's end-effector frame
        return f.CartesianMotion(f.Affine(relative), f.ReferenceType.Relative)
