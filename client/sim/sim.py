"""The simulation core: one MuJoCo model and data, the joint servo setpoint, the microphones and
the camera, advanced together on simulated time.

Physics steps at 2 ms; the arm is commanded at the control rate (30 Hz) through `SimArm`, which
sets a joint target reached by linear interpolation over the command's duration (what a joint
impedance controller fed at 30 Hz does). Each physics step records the tool's contact features
for the audio synthesiser; camera frames are rendered when their capture time comes. Time only
moves in `advance_to` (the simulated clock), so a run is deterministic for a given seed however
slow the machine is.
"""

from __future__ import annotations

import contextlib
import io
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from client.interfaces import AudioBlock, CameraFrame
from client.sim.audio import AudioModel, ContactAudioSynth


def _import_mujoco():
    # Off-screen rendering on a machine without a display: OSMesa (Debian libosmesa6), unless the
    # user chose another backend (egl on a GPU machine).
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    import mujoco

    return mujoco


# What the simulated arm reports as its estimated external wrench: the true contact wrench on the
# tool through a first-order low-pass (libfranka estimates O_F_ext_hat_K from joint torque
# sensors; its published examples filter it, and a few milliseconds of lag is the right order)
# plus white noise of the order of the estimate's noise at rest (about 0.5 N, 0.05 N m).
WRENCH_FILTER_TAU_S = 0.01
WRENCH_NOISE_N = 0.5
WRENCH_NOISE_NM = 0.05
# Time constant of the first-order smoothing of the joint servo's command (set point plus its
# velocity fed forward), as a motion generator's output is smooth.
COMMAND_SMOOTHING_TAU_S = 0.01
# A hold stops the set point along its path at this joint deceleration (a fraction of
# libfranka's joint acceleration limits, 7.5-20 rad/s^2, as a stop motion stays inside them).
HOLD_DECELERATION_RAD_S2 = 5.0


@dataclass(frozen=True)
class ToolContact:
    """One tool contact in the current physics step."""

    other_geom: str
    normal_force_n: float
    slip_speed_mps: float


@dataclass(frozen=True)
class RobotContact:
    """One contact of a link, the hand or a finger with the world in the current step."""

    robot_body: str
    other_geom: str
    normal_force_n: float


class Simulation:
    """MuJoCo model + data + setpoint interpolation + audio + camera on one simulated clock.

    `render_size` is (height, width) of the camera frames, or None for no camera (fast runs);
    `tool_tcp` is the flange -> tool-point transform the arm reports its pose at."""

    def __init__(
        self,
        xml: str,
        *,
        tool_tcp: np.ndarray,
        render_size: tuple[int, int] | None = (480, 640),
        camera_rate_hz: float = 30.0,
        jpeg_quality: int = 90,
        audio_model: AudioModel | None = None,
        seed: int = 0,
    ) -> None:
        mujoco = _import_mujoco()
        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.tool_tcp = np.array(tool_tcp, dtype=np.float64)
        self.audio_model = audio_model or AudioModel()
        sps = self.audio_model.rate_hz * self.dt
        if abs(sps - round(sps)) > 1e-9:
            raise ValueError(
                f"audio rate {self.audio_model.rate_hz} Hz is not a whole number of samples per "
                f"physics step {self.dt} s"
            )
        self.synth = ContactAudioSynth(self.audio_model, round(sps), seed=seed)
        self._audio_blocks: list[AudioBlock] = []
        self._frames: list[CameraFrame] = []
        self.camera_rate_hz = float(camera_rate_hz)
        self.jpeg_quality = int(jpeg_quality)
        self.render_size = render_size
        self._renderer = None
        if render_size is not None:
            h, w = (int(v) for v in render_size)
            if h <= 0 or w <= 0:
                raise ValueError(f"render_size must be positive (height, width), got {render_size}")
            try:
                self._renderer = mujoco.Renderer(self.model, h, w)
            except Exception as exc:
                raise RuntimeError(
                    f"off-screen rendering failed ({exc}); MuJoCo picks its OpenGL backend when "
                    f"first imported: set MUJOCO_GL=osmesa (with Debian's libosmesa6) before "
                    f"anything imports mujoco (MUJOCO_GL is now "
                    f"{os.environ.get('MUJOCO_GL')!r}), or use render_size=None"
                ) from exc
        self._next_frame_index = 0
        self._camera_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "main")
        # Arm joints/actuators are the first seven; the tool is the body named "tool"; the arm
        # is the tree under the tool's root body (the FR3's base, client.sim.mjcf).
        m = self.model
        self._tool_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")
        self._flange_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
        if self._tool_body < 0 or self._flange_site < 0:
            raise ValueError("the model needs a body 'tool' and a site 'flange' (client.sim.mjcf)")
        self._tool_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self._tool_body}
        root = int(m.body_rootid[self._tool_body])
        self._robot_geoms = {
            g
            for g in range(m.ngeom)
            if int(m.body_rootid[m.geom_bodyid[g]]) == root and g not in self._tool_geoms
        }
        for i in range(7):
            j = self.model.joint(f"joint{i + 1}")
            if int(j.qposadr[0]) != i or int(j.dofadr[0]) != i:
                raise ValueError("the arm's joints must come first in the model (qpos[:7])")
        # Commands may come from another thread (a safety watchdog on a wall clock in realtime
        # mode) while the physics steps: the setpoint is guarded.
        self._lock = threading.RLock()
        self._kv_over_kp = -self.model.actuator_biasprm[:7, 2] / self.model.actuator_gainprm[:7, 0]
        self._ctrl = self.data.qpos[:7].copy()
        self._ff_alpha = 1.0 - float(np.exp(-self.dt / COMMAND_SMOOTHING_TAU_S))
        self._q_from = self.data.qpos[:7].copy()
        self._q_to = self._q_from.copy()
        self._t0 = 0.0
        self._t1 = 0.0
        self._stop_v: np.ndarray | None = None  # a hold's initial velocity while it stops
        self._prev_tcp_speed = 0.0
        self._prev_tcp = None
        self.tool_contacts: list[ToolContact] = []
        self.tool_force_n = 0.0
        # Contacts of the links, hand and fingers with the world (not the tool's): they count in
        # the wrench the arm reports (as on a Franka, whose estimate comes from joint torques),
        # not in the tool's contacts, force and audio.
        self.robot_contacts: list[RobotContact] = []
        self.robot_force_n = 0.0
        # The true external wrench at the tool point (base frame) and what a Franka-like
        # estimator would report of it (low-passed, noisy): see `_contact_features`.
        self.tool_wrench = np.zeros(6)
        self.wrench_estimate = np.zeros(6)
        self._wrench_reported = np.zeros(6)
        self._wrench_rng = np.random.default_rng([int(seed), 7])
        self._wrench_alpha = 1.0 - float(np.exp(-self.dt / WRENCH_FILTER_TAU_S))
        self.step_hooks: list[Callable[[Simulation], None]] = []
        self._f6 = np.zeros(6)
        self._jacp = np.zeros((3, self.model.nv))
        self._jacp2 = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))

    # -- state ------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[:7].copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel[:7].copy()

    @property
    def external_wrench(self) -> np.ndarray:
        """The estimated external wrench at the tool point, base frame (force N, torque N m), as
        a Franka's O_F_ext_hat_K would report it: the tool's contacts with the world, plus the
        links', hand's and fingers' contacts mapped through the joint torques they cause
        ((J^T)^+ J_c^T f, what an estimator from joint torques sees), low-passed and noisy.
        Contacts within the arm (self-collision) are not in it."""
        return self._wrench_reported.copy()

    def flange_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self._flange_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self._flange_site]
        return T

    def tcp_pose(self) -> np.ndarray:
        return self.flange_pose() @ self.tool_tcp

    def set_arm(self, q: np.ndarray) -> None:
        """Teleport the arm to q at rest (episode start) and make q the servo target."""
        q = np.asarray(q, dtype=np.float64)
        self.data.qpos[:7] = q
        self.data.qvel[:7] = 0.0
        self.data.ctrl[:7] = q
        self._ctrl = q.copy()
        self._q_from = q.copy()
        self._q_to = q.copy()
        self._stop_v = None
        self._t0 = self._t1 = self.time
        self.mujoco.mj_forward(self.model, self.data)
        self._prev_tcp = self.tcp_pose()[:3, 3].copy()

    def settle(self, seconds: float) -> None:
        """Let free objects come to rest before the episode clock starts (no audio, no frames)."""
        for _ in range(round(seconds / self.dt)):
            self.data.ctrl[:7] = self._q_to
            self.mujoco.mj_step(self.model, self.data)
        self.data.time = 0.0
        self._t0 = self._t1 = 0.0
        self._prev_tcp = self.tcp_pose()[:3, 3].copy()
        if self._renderer is not None and self._next_frame_index == 0:
            self._render_frame()  # frame 0 at t = 0, so the first observation has an image

    # -- commands ---------------------------------------------------------------------------
    def command_q(self, q_target: np.ndarray, duration_s: float) -> None:
        """Move the servo setpoint linearly from where it is now to q_target over duration_s."""
        with self._lock:
            self._q_from = self.setpoint()
            self._q_to = np.asarray(q_target, dtype=np.float64).copy()
            self._stop_v = None
            self._t0 = self.time
            self._t1 = self.time + max(float(duration_s), self.dt)

    def hold(self) -> None:
        """Bring the set point to a stop along its path, as a Franka's stop motion does: it
        keeps its current velocity's direction and slows smoothly (no joint faster than
        HOLD_DECELERATION_RAD_S2), so a moving arm comes to rest without reversing."""
        with self._lock:
            q = self.setpoint()
            v = self.setpoint_velocity()
            peak = float(np.max(np.abs(v)))
            self._q_from = q
            self._t0 = self.time
            if peak < 1e-9:
                self._q_to = q.copy()
                self._t1 = self.time
                self._stop_v = None
                return
            # a raised-cosine velocity ramp: no acceleration step at either end (an impedance
            # fed one would ring); its peak deceleration is v pi / (2 T)
            duration = np.pi * peak / (2 * HOLD_DECELERATION_RAD_S2)
            self._stop_v = v
            self._q_to = q + v * duration / 2
            self._t1 = self.time + duration

    def setpoint_velocity(self) -> np.ndarray:
        """The set point's velocity (rad/s): constant while it moves to the target (falling to
        zero during a hold's stop), then 0."""
        with self._lock:
            if self._t1 <= self._t0 or not self._t0 <= self.time < self._t1:
                return np.zeros(7)
            if self._stop_v is not None:
                phase = np.pi * (self.time - self._t0) / (self._t1 - self._t0)
                return self._stop_v * (1.0 + np.cos(phase)) / 2
            return (self._q_to - self._q_from) / (self._t1 - self._t0)

    def setpoint(self) -> np.ndarray:
        with self._lock:
            if self._t1 <= self._t0 or self.time >= self._t1:
                return self._q_to.copy()
            tau = max(self.time - self._t0, 0.0)
            if self._stop_v is not None:
                span = self._t1 - self._t0
                ramp = tau / 2 + span / (2 * np.pi) * np.sin(np.pi * tau / span)
                return self._q_from + self._stop_v * ramp
            a = min(tau / (self._t1 - self._t0), 1.0)
            return self._q_from + a * (self._q_to - self._q_from)

    # -- time -------------------------------------------------------------------------------
    def advance_to(self, t_s: float) -> None:
        """Step physics (and microphones and camera) until simulated time reaches t_s."""
        while self.data.time + 0.5 * self.dt <= t_s:
            self.step()

    def step(self) -> None:
        mj = self.mujoco
        # A position actuator gives kp (ctrl - q) - kv dq; shifting ctrl by kv / kp times the
        # set point's velocity makes it the impedance law kp (q_d - q) + kv (dq_d - dq).
        # The command is smoothed over a few milliseconds, as a motion generator's is: a step in
        # the set point's velocity (a new target every control period) would be a torque step
        # and a contact spike. Position and velocity are smoothed together, so they agree.
        raw = self.setpoint() + self._kv_over_kp * self.setpoint_velocity()
        self._ctrl += self._ff_alpha * (raw - self._ctrl)
        self.data.ctrl[:7] = self._ctrl
        mj.mj_step(self.model, self.data)
        self._contact_features()
        for hook in self.step_hooks:
            hook(self)
        if self._renderer is not None:
            while self.data.time + 1e-9 >= self._next_frame_index / self.camera_rate_hz:
                self._render_frame()

    def _contact_features(self) -> None:
        mj, m, d = self.mujoco, self.model, self.data
        tcp = self.tcp_pose()[:3, 3]
        tcp_speed = 0.0 if self._prev_tcp is None else float(np.linalg.norm(tcp - self._prev_tcp))
        tcp_speed /= self.dt
        self._prev_tcp = tcp.copy()
        contacts: list[ToolContact] = []
        robot_contacts: list[RobotContact] = []
        total_f = 0.0
        slip_weighted = 0.0
        wrench = np.zeros(6)
        tau_robot = None  # joint torques of the links' and hand's world contacts
        arm = self._robot_geoms
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = int(con.geom1), int(con.geom2)
            if g1 in self._tool_geoms and g2 not in self._tool_geoms and g2 not in arm:
                other = g2
            elif g2 in self._tool_geoms and g1 not in self._tool_geoms and g1 not in arm:
                other = g1
            elif (g1 in arm) != (g2 in arm) and not (
                g1 in self._tool_geoms or g2 in self._tool_geoms
            ):
                # a link, the hand or a finger against the world: its joint torques J^T f
                mine, other = (g1, g2) if g1 in arm else (g2, g1)
                mj.mj_contactForce(m, d, i, self._f6)
                f_world = con.frame.reshape(3, 3).T @ self._f6[:3]
                if mine == g1:
                    f_world = -f_world  # the force on the arm's geom
                mj.mj_jac(m, d, self._jacp2, None, con.pos, int(m.geom_bodyid[mine]))
                tau = self._jacp2[:, :7].T @ f_world
                tau_robot = tau if tau_robot is None else tau_robot + tau
                robot_contacts.append(
                    RobotContact(
                        mj.mj_id2name(m, mj.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[mine])),
                        mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, other) or f"geom{other}",
                        max(float(self._f6[0]), 0.0),
                    )
                )
                continue
            else:
                continue  # within the arm, or the world with itself
            mj.mj_contactForce(m, d, i, self._f6)
            fn = max(float(self._f6[0]), 0.0)
            point = con.pos
            # The contact frame's rows are (normal, tangent, tangent); the normal points from
            # geom1 to geom2 and the force is the one geom1 exerts on geom2.
            f_world = con.frame.reshape(3, 3).T @ self._f6[:3]
            if g1 in self._tool_geoms:
                f_world = -f_world
            wrench[:3] += f_world
            wrench[3:] += np.cross(point - tcp, f_world)
            mj.mj_jac(m, d, self._jacp, None, point, self._tool_body)
            v = self._jacp @ d.qvel
            ob = int(m.geom_bodyid[other])
            if ob != 0:
                mj.mj_jac(m, d, self._jacp2, None, point, ob)
                v = v - self._jacp2 @ d.qvel
            normal = con.frame[:3]
            v_t = v - np.dot(v, normal) * normal
            slip = float(np.linalg.norm(v_t))
            name = mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, other) or f"geom{other}"
            contacts.append(ToolContact(name, fn, slip))
            total_f += fn
            slip_weighted += fn * slip
        if tau_robot is not None:
            # What a joint-torque estimator makes of the links' contacts: the wrench at the
            # tool point with the same joint torques, (J^T)^+ tau, as libfranka's O_F_ext_hat_K.
            mj.mj_jac(m, d, self._jacp, self._jacr, tcp, self._tool_body)
            jt = np.vstack([self._jacp[:, :7], self._jacr[:, :7]]).T
            wrench = wrench + np.linalg.lstsq(jt, tau_robot, rcond=None)[0]
        self.tool_contacts = contacts
        self.tool_force_n = total_f
        self.robot_contacts = robot_contacts
        self.robot_force_n = float(sum(c.normal_force_n for c in robot_contacts))
        self.tool_wrench = wrench
        noise = self._wrench_rng.normal(0.0, 1.0, 6)
        noise[:3] *= WRENCH_NOISE_N
        noise[3:] *= WRENCH_NOISE_NM
        self.wrench_estimate += self._wrench_alpha * (wrench - self.wrench_estimate)
        self._wrench_reported = self.wrench_estimate + noise
        slip_mean = slip_weighted / total_f if total_f > 1e-9 else 0.0
        joint_speed = float(np.abs(d.qvel[:7]).sum())
        # the motor noise follows the commanded motion (the set point's joint speeds)
        commanded = float(np.abs(self.setpoint_velocity()).sum())
        self.synth.add_step(total_f, slip_mean, self._prev_tcp_speed, joint_speed, commanded)
        self._prev_tcp_speed = tcp_speed

    def _render_frame(self) -> None:
        from PIL import Image

        self._renderer.update_scene(self.data, camera=self._camera_id)
        rgb = self._renderer.render()
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=self.jpeg_quality)
        self._frames.append(
            CameraFrame(buf.getvalue(), float(self.data.time), self._next_frame_index)
        )
        self._next_frame_index += 1

    def render_rgb(self) -> np.ndarray:
        """The camera image of the current state (for figures and checks)."""
        if self._renderer is None:
            raise RuntimeError("this simulation was built without a camera (render_size=None)")
        self._renderer.update_scene(self.data, camera=self._camera_id)
        return self._renderer.render().copy()

    # -- sensor output ----------------------------------------------------------------------
    def take_audio(self) -> list[AudioBlock]:
        """Audio blocks for everything simulated since the last call."""
        if self.synth.pending_samples:
            first = self.synth.next_sample_index
            samples = self.synth.render()
            self._audio_blocks.append(
                AudioBlock(samples, first, self.synth.capture_time(first), False)
            )
        out, self._audio_blocks = self._audio_blocks, []
        return out

    def take_frames(self) -> list[CameraFrame]:
        out, self._frames = self._frames, []
        return out

    def close(self) -> None:
        if self._renderer is not None:
            with contextlib.suppress(Exception):  # GL teardown problems must not mask results
                self._renderer.close()
            self._renderer = None
