"""The safety layer: the only way an action reaches an arm.

A policy's 6-D delta end-effector action (convention in `ht_service.geometry`) becomes a joint
target here, after every check below, in this order:

1. invalid action (wrong shape, NaN/inf): refused, the arm holds;
2. per-step clamp: translation norm <= 1 cm, rotation-delta norm <= 0.05 rad (scaled, direction
   kept);
3. tracking: if the arm has fallen far behind its last target (contact, a collision, a
   stopped controller), the next delta is applied to the measured pose instead, so a blocked
   arm is never wound up against an obstacle;
4. workspace box on the end-effector position (clamped; never pushes an arm that starts
   outside the box further out, lets it move back in);
5. IK within the joint limits shrunk by a margin (refused, the arm holds, when the target
   needs a joint inside the margin or is unreachable);
6. joint velocity and Cartesian velocity limits, well under libfranka's (the joint step is
   scaled down so every limit holds over the control period).

A watchdog holds the arm when no fresh action arrives by the deadline, and any exception from
the arm (or inside this layer) stops the arm cleanly and refuses everything afterwards.
Every clamp and refusal is counted in `interventions`, which the status line shows.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from client import kinematics
from client.interfaces import Arm, ArmState, ArmTarget, Clock

log = logging.getLogger(__name__)

# libfranka's Cartesian limits (DESIGN.md §3.4), for the documentation table and checks.
FRANKA_MAX_TRANSLATION_SPEED_M_S = 1.7
FRANKA_MAX_ROTATION_SPEED_RAD_S = 2.5


@dataclass(frozen=True)
class SafetyConfig:
    """Limits applied to every command. Defaults are deliberately conservative for a first run
    next to a real arm; docs/client.md has the table with libfranka's figures beside them."""

    # Per-step clamp on the action itself (at 30 Hz: 0.3 m/s, 1.5 rad/s).
    max_step_translation_m: float = 0.01
    max_step_rotation_rad: float = 0.05
    # Axis-aligned box for the end-effector position in the base frame, metres.
    workspace_min_m: tuple[float, float, float] = (0.20, -0.45, 0.02)
    workspace_max_m: tuple[float, float, float] = (0.80, 0.45, 0.80)
    # IK keeps every joint this far inside libfranka's limits.
    joint_margin_rad: float = 0.05
    # Joint speed limit as a fraction of libfranka's (2.175 rad/s joints 1-4, 2.61 rad/s 5-7).
    joint_velocity_fraction: float = 0.25
    # End-effector speed limits (libfranka: 1.7 m/s, 2.5 rad/s).
    max_translation_speed_m_s: float = 0.25
    max_rotation_speed_rad_s: float = 1.0
    # Rebase on the measured pose when the last target is this far from it.
    max_tracking_error_m: float = 0.03
    max_tracking_error_rad: float = 0.3
    # The watchdog holds the arm this long after the last action's control period ended.
    watchdog_grace_s: float = 0.0
    # IK acceptance tolerance (the solver itself goes to 10 µm / 10 µrad).
    ik_tolerance_m: float = 1e-4
    ik_tolerance_rad: float = 1e-3
    # Pull towards mid-range in the IK's null space, per iteration; small, so the elbow drifts
    # slowly instead of moving in ways the policy did not ask for.
    ik_nullspace_gain: float = 0.002
    # The control period a target must be reached in; None: 1 / the arm's control rate.
    control_period_s: float | None = None

    def __post_init__(self) -> None:
        positive = (
            "max_step_translation_m",
            "max_step_rotation_rad",
            "joint_velocity_fraction",
            "max_translation_speed_m_s",
            "max_rotation_speed_rad_s",
            "max_tracking_error_m",
            "max_tracking_error_rad",
            "ik_tolerance_m",
            "ik_tolerance_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not 0 < self.joint_velocity_fraction <= 1:
            raise ValueError(
                f"joint_velocity_fraction must be in (0, 1], got {self.joint_velocity_fraction}"
            )
        if self.max_translation_speed_m_s >= FRANKA_MAX_TRANSLATION_SPEED_M_S:
            raise ValueError(
                f"max_translation_speed_m_s must be under libfranka's "
                f"{FRANKA_MAX_TRANSLATION_SPEED_M_S} m/s, got {self.max_translation_speed_m_s}"
            )
        if self.max_rotation_speed_rad_s >= FRANKA_MAX_ROTATION_SPEED_RAD_S:
            raise ValueError(
                f"max_rotation_speed_rad_s must be under libfranka's "
                f"{FRANKA_MAX_ROTATION_SPEED_RAD_S} rad/s, got {self.max_rotation_speed_rad_s}"
            )
        lo = np.asarray(self.workspace_min_m, dtype=float)
        hi = np.asarray(self.workspace_max_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                f"workspace_min_m must be 3 values each below workspace_max_m, got "
                f"{self.workspace_min_m} and {self.workspace_max_m}"
            )
        span = kinematics.JOINT_UPPER - kinematics.JOINT_LOWER
        if not 0 <= self.joint_margin_rad < float(span.min()) / 2:
            raise ValueError(f"joint_margin_rad out of range: {self.joint_margin_rad}")
        if not 0 <= self.ik_nullspace_gain <= 0.2:
            raise ValueError(f"ik_nullspace_gain must be in [0, 0.2], got {self.ik_nullspace_gain}")
        if self.watchdog_grace_s < 0:
            raise ValueError(f"watchdog_grace_s must be >= 0, got {self.watchdog_grace_s}")
        if self.control_period_s is not None and not self.control_period_s > 0:
            raise ValueError(f"control_period_s must be positive, got {self.control_period_s}")

    @property
    def joint_velocity_limit(self) -> np.ndarray:
        return kinematics.JOINT_VELOCITY_LIMIT * self.joint_velocity_fraction

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SafetyConfig:
        """From `to_dict()` output or a partial dict (missing keys keep their defaults)."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown safety settings {unknown}; known: {sorted(known)}")
        kw = dict(d)
        for key in ("workspace_min_m", "workspace_max_m"):
            if key in kw:
                kw[key] = tuple(float(v) for v in kw[key])
        return cls(**kw)


class SafetyStopError(RuntimeError):
    """The safety layer stopped the arm; no further commands are accepted."""


@dataclass(frozen=True)
class SafetyStep:
    """What the safety layer did with one action."""

    target: ArmTarget | None  # None: refused (the arm holds)
    interventions: tuple[str, ...] = ()
    reason: str = ""

    @property
    def refused(self) -> bool:
        return self.target is None


@dataclass
class _Reference:
    q: np.ndarray
    pose: np.ndarray


def _lazy_geometry():
    from ht_service import geometry

    return geometry


class SafetyLayer:
    """Wraps an arm; `step(delta)` is the only path from an action to `arm.command`.

    `tool` is the flange->end-effector transform the arm reports `ee_pose` with; the layer
    checks at start that FK with it matches the arm's pose, so IK and the arm agree."""

    def __init__(
        self,
        arm: Arm,
        clock: Clock,
        config: SafetyConfig | None = None,
        *,
        tool: np.ndarray | None = None,
        on_stop: Callable[[str], None] | None = None,
    ) -> None:
        self.arm = arm
        self.clock = clock
        self.config = SafetyConfig() if config is None else config
        self.tool = None if tool is None else np.asarray(tool, dtype=np.float64)
        self.on_stop = on_stop
        self.interventions: collections.Counter[str] = collections.Counter()
        self.stopped = False
        self.stop_reason = ""
        self.held = False
        self._lock = threading.RLock()
        self._ref: _Reference | None = None
        self._deadline_s: float | None = None
        self._watchdog_thread: threading.Thread | None = None
        self._watchdog_stop = threading.Event()
        state = self._guarded(self.arm.state)
        self._check_tool(state)

    # -- public API -----------------------------------------------------------------------

    @property
    def period_s(self) -> float:
        if self.config.control_period_s is not None:
            return self.config.control_period_s
        return 1.0 / float(self.arm.control_rate_hz)

    @property
    def intervention_count(self) -> int:
        return int(sum(self.interventions.values()))

    def step(self, delta_ee: np.ndarray, now_s: float | None = None) -> SafetyStep:
        """Check one action and command the arm with the result (or hold it). `now_s` is the
        control tick's time (default: the clock's now); the watchdog deadline is one control
        period after it."""
        with self._lock:
            if self.stopped:
                raise SafetyStopError(f"safety layer stopped: {self.stop_reason}")
            try:
                result = self._plan(delta_ee)
                if result.target is None:
                    self._hold_locked()
                else:
                    self.arm.command(result.target)
                    self.held = False
                    self._ref = _Reference(q=result.target.q, pose=result.target.ee_pose)
                    t = self.clock.now() if now_s is None else float(now_s)
                    self._deadline_s = t + self.period_s + self.config.watchdog_grace_s
            except Exception as exc:
                self._stop_locked(f"error while commanding the arm: {exc!r}")
                raise SafetyStopError(f"safety layer stopped: {self.stop_reason}") from exc
            for name in result.interventions:
                self.interventions[name] += 1
            return result

    def hold(self, reason: str = "hold") -> None:
        """Hold the current pose (end of a chunk with nothing fresh, a refused action)."""
        with self._lock:
            if self.stopped:
                return
            try:
                self._hold_locked()
            except Exception as exc:
                self._stop_locked(f"error while holding: {exc!r}")
                raise SafetyStopError(f"safety layer stopped: {self.stop_reason}") from exc
            log.debug("hold: %s", reason)

    def check_watchdog(self, now_s: float | None = None, extra_grace_s: float = 0.0) -> bool:
        """Hold the arm if the last action's period has run out with nothing fresh.
        Returns True when this call tripped the watchdog. Call it every control period (the
        executor does), or run `start_watchdog_thread` with a wall clock."""
        with self._lock:
            if self.stopped or self.held or self._deadline_s is None:
                return False
            now = self.clock.now() if now_s is None else now_s
            if now < self._deadline_s + extra_grace_s:
                return False
            self.interventions["watchdog"] += 1
            log.warning(
                "watchdog: no fresh action by %.3f s (now %.3f s); holding", self._deadline_s, now
            )
            try:
                self._hold_locked()
            except Exception as exc:
                self._stop_locked(f"error while holding for the watchdog: {exc!r}")
            return True

    @property
    def deadline_s(self) -> float | None:
        return self._deadline_s

    def stop(self, reason: str = "stop requested") -> None:
        """Clean stop: hold, release the arm, refuse every later command. Idempotent."""
        with self._lock:
            if not self.stopped:
                self._stop_locked(reason, error=False)
        self.stop_watchdog_thread()

    def start_watchdog_thread(self, poll_s: float | None = None) -> None:
        """Check the watchdog from a background thread, so a main loop that hangs (blocked on
        the network, a stuck source) still gets the arm held. Only meaningful with a wall
        clock; simulated time is checked by the executor. It holds within 0.75 of a period
        after the deadline."""
        if self._watchdog_thread is not None:
            return
        interval = self.period_s / 4 if poll_s is None else poll_s
        self._watchdog_stop.clear()

        def run() -> None:
            while not self._watchdog_stop.wait(interval):
                if self.stopped:
                    return
                # Half a period of slack: the control loop's own tick, which is due exactly
                # at the deadline, must not race this thread into a spurious hold.
                self.check_watchdog(extra_grace_s=self.period_s / 2)

        self._watchdog_thread = threading.Thread(target=run, name="safety-watchdog", daemon=True)
        self._watchdog_thread.start()

    def stop_watchdog_thread(self) -> None:
        thread = self._watchdog_thread
        if thread is None:
            return
        self._watchdog_stop.set()
        if thread is not threading.current_thread():
            thread.join(timeout=1.0)
        self._watchdog_thread = None

    def __enter__(self) -> SafetyLayer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.stop("context exit")
            return
        with self._lock:
            if not self.stopped:
                self._stop_locked(f"exception: {exc!r}")
        self.stop_watchdog_thread()

    # -- internals ------------------------------------------------------------------------

    def _guarded(self, fn: Callable[[], ArmState]) -> ArmState:
        try:
            return fn()
        except Exception as exc:
            with self._lock:
                self._stop_locked(f"error reading the arm state: {exc!r}")
            raise SafetyStopError(f"safety layer stopped: {self.stop_reason}") from exc

    def _check_tool(self, state: ArmState) -> None:
        expected = kinematics.fk(state.q, self.tool)
        err = kinematics.pose_error(expected, np.asarray(state.ee_pose, dtype=float))
        if np.linalg.norm(err[:3]) > 1e-3 or np.linalg.norm(err[3:]) > 1e-2:
            raise ValueError(
                "the arm's ee_pose does not match FK(q) with the given tool "
                f"(off by {np.linalg.norm(err[:3]) * 1e3:.1f} mm, "
                f"{np.linalg.norm(err[3:]):.3f} rad): pass tool= the arm's flange->EE transform"
            )

    def _hold_locked(self) -> None:
        self.arm.hold()
        self.held = True
        self._ref = None  # the next action starts from where the arm actually is
        self._deadline_s = None

    def _stop_locked(self, reason: str, error: bool = True) -> None:
        self.stopped = True
        self.stop_reason = reason
        if error:
            log.error("safety stop: %s", reason)
        else:
            log.info("safety stop: %s", reason)
        try:
            self.arm.stop()
        except Exception as exc:  # the arm is already failing; record and carry on stopping
            log.error("arm.stop() failed during a safety stop: %r", exc)
        if self.on_stop is not None:
            try:
                self.on_stop(reason)
            except Exception as exc:
                log.error("on_stop callback failed: %r", exc)

    def _plan(self, delta_ee: np.ndarray) -> SafetyStep:
        cfg = self.config
        geometry = _lazy_geometry()
        flags: list[str] = []
        delta = np.asarray(delta_ee, dtype=np.float64)
        if delta.shape != (6,) or not np.all(np.isfinite(delta)):
            return SafetyStep(None, ("invalid_action",), f"invalid action {delta_ee!r}")
        delta = delta.copy()

        # 2. per-step clamp
        t_norm = float(np.linalg.norm(delta[:3]))
        if t_norm > cfg.max_step_translation_m:
            delta[:3] *= cfg.max_step_translation_m / t_norm
            flags.append("step_translation")
        r_norm = float(np.linalg.norm(delta[3:]))
        if r_norm > cfg.max_step_rotation_rad:
            delta[3:] *= cfg.max_step_rotation_rad / r_norm
            flags.append("step_rotation")

        # 3. reference: the last target, unless the arm is far from it
        state = self.arm.state()
        measured = _Reference(
            q=np.asarray(state.q, dtype=float), pose=kinematics.fk(state.q, self.tool)
        )
        ref = self._ref if self._ref is not None else measured
        if self._ref is not None:
            lag = kinematics.pose_error(measured.pose, ref.pose)
            if (
                np.linalg.norm(lag[:3]) > cfg.max_tracking_error_m
                or np.linalg.norm(lag[3:]) > cfg.max_tracking_error_rad
            ):
                ref = measured
                flags.append("tracking")

        target_pose = geometry.apply_delta(ref.pose, delta)

        # 4. workspace box, widened to include where the arm already is
        lo = np.minimum(np.asarray(cfg.workspace_min_m, dtype=float), ref.pose[:3, 3])
        hi = np.maximum(np.asarray(cfg.workspace_max_m, dtype=float), ref.pose[:3, 3])
        clipped = np.clip(target_pose[:3, 3], lo, hi)
        if not np.array_equal(clipped, target_pose[:3, 3]):
            target_pose[:3, 3] = clipped
            flags.append("workspace")

        # 5. IK inside the margin (widened to include the current joints, as for the box)
        j_lo = np.minimum(kinematics.JOINT_LOWER + cfg.joint_margin_rad, ref.q)
        j_hi = np.maximum(kinematics.JOINT_UPPER - cfg.joint_margin_rad, ref.q)
        res = kinematics.solve_ik(
            target_pose,
            ref.q,
            tool=self.tool,
            lower=j_lo,
            upper=j_hi,
            position_tol_m=min(1e-5, cfg.ik_tolerance_m),
            rotation_tol_rad=min(1e-5, cfg.ik_tolerance_rad),
            max_iterations=100,
            nullspace_gain=cfg.ik_nullspace_gain,
        )
        if not (
            res.position_error_m <= cfg.ik_tolerance_m
            and res.rotation_error_rad <= cfg.ik_tolerance_rad
        ):
            free = kinematics.solve_ik(target_pose, ref.q, tool=self.tool, max_iterations=100)
            if free.converged:
                return SafetyStep(
                    None, (*flags, "joint_margin"), "target needs a joint inside the margin"
                )
            return SafetyStep(None, (*flags, "ik_unreachable"), "target is out of reach")

        # 6. velocity limits: scale the joint step until every limit holds over the period
        period = self.period_s
        dq = res.q - ref.q
        scale = 1.0
        vmax = cfg.joint_velocity_limit
        joint_scale = float(np.min(vmax * period / np.maximum(np.abs(dq), 1e-12)))
        if joint_scale < 1.0:
            scale = joint_scale
            flags.append("joint_velocity")
        cart_flag = False
        for _ in range(4):
            q_new = ref.q + scale * dq
            pose_new = kinematics.fk(q_new, self.tool)
            move = kinematics.pose_error(ref.pose, pose_new)
            v_lin = float(np.linalg.norm(move[:3])) / period
            v_rot = float(np.linalg.norm(move[3:])) / period
            over = max(v_lin / cfg.max_translation_speed_m_s, v_rot / cfg.max_rotation_speed_rad_s)
            if over <= 1.0:
                break
            scale *= 0.999 / over
            cart_flag = True
        else:
            return SafetyStep(None, (*flags, "cartesian_velocity"), "cannot meet the speed limits")
        if cart_flag:
            flags.append("cartesian_velocity")

        target = ArmTarget(
            q=q_new,
            ee_pose=pose_new,
            delta_ee=geometry.pose_delta(ref.pose, pose_new),
            duration_s=period,
        )
        return SafetyStep(target, tuple(flags))
