"""`ht-client`: the robot-side command.

    ht-client run    --server ws://HOST:8000/v1/stream [--token T] --arm sim|franka|kinematic
                     [--duration S] [--record EPISODE.h5]
    ht-client record --teleop keyboard|spacemouse --arm ... --out FOLDER [--task NAME]
    ht-client devices

`run` executes a served policy through the safety layer with a live status line (tick rate,
round-trip latency, dropped actions, stale replies, safety interventions) and can record the
episode. `record` drives the arm from a teleoperation device and writes a crash-safe episode
file (the policy issue's format). The arm is the simulator (`--arm sim`, a task from
`client.sim`), a Franka through franky (`--arm franka --franka-host IP`), or `kinematic`, an
ideal arm that moves nothing real (a dry run of everything else). Sensors: the simulator's own,
or `--audio-device` / `--camera`, or `--replay EPISODE.h5`.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from client.interfaces import Arm, Clock, SensorPacket, SensorSource

log = logging.getLogger("client")


class _NoSensors(SensorSource):
    """For dry runs without any capture: an empty stream with the declared format."""

    def __init__(self, rate: int, channels: int, dtype: str) -> None:
        self.audio_rate_hz, self.audio_channels, self.audio_dtype = rate, channels, dtype
        self.camera_rate_hz = 30.0

    def poll(self) -> SensorPacket:
        return SensorPacket()


@dataclass
class Rig:
    arm: Arm
    sensors: SensorSource
    clock: Clock
    tool: Any
    task: Any = None  # a client.sim task, when simulated
    simulated_time: bool = False

    def close(self) -> None:
        try:
            self.sensors.close()
        finally:
            if self.task is not None:
                self.task.close()
            close_arm = getattr(self.arm, "close", None)
            if close_arm is not None:
                close_arm()  # a Franka's connection is released, so the next run can connect


def _add_rig_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arm", choices=("sim", "franka", "kinematic"), required=True)
    p.add_argument("--franka-host", help="the robot's FCI address (--arm franka)")
    p.add_argument("--franka-mode", choices=("joint", "cartesian", "delta"), default="joint")
    p.add_argument("--dynamics-factor", type=float, default=0.3, help="franky, 0..1")
    p.add_argument(
        "--robot", choices=("panda", "fr3"), default=None,
        help="arm model for the joint position and velocity limits (IK, margins, speeds): "
        "default fr3 for --arm franka and the simulator (an FR3), panda for the kinematic arm",
    )  # fmt: skip
    p.add_argument("--task", default="spatula", help="simulated task (--arm sim), or a label")
    p.add_argument("--setting", default="train", help="visual setting (sim) or a label")
    p.add_argument("--seed", type=int, default=0, help="simulated episode seed")
    p.add_argument("--realtime", action="store_true", help="sim: follow the wall clock")
    p.add_argument("--replay", type=Path, help="sensors from this episode file")
    p.add_argument("--audio-device", help="sounddevice input device (index or name)")
    p.add_argument("--audio-rate", type=int, default=32000)
    p.add_argument("--audio-channels", type=int, default=4)
    p.add_argument("--audio-dtype", default="int16", choices=("int16", "int32", "float32"))
    p.add_argument(
        "--input-channels", default=None,
        help="which inputs of the audio interface are the piezos, e.g. 0,1,2,3 (in order; "
        "default: the first --audio-channels)",
    )  # fmt: skip
    p.add_argument(
        "--channel-mask", default=None,
        help="which capture channels the frontend averages, e.g. 1,1,0,1 (default: all, or "
        "the dead microphones left out, see --no-auto-channel-mask)",
    )  # fmt: skip
    p.add_argument(
        "--no-auto-channel-mask", action="store_true",
        help="do not leave microphones the health check finds dead out of the channel mask",
    )  # fmt: skip
    p.add_argument("--camera", default="none", help="none | opencv[:INDEX] | realsense[:SERIAL]")
    p.add_argument(
        "--camera-latency", type=float, default=None,
        help="exposure-to-delivery delay subtracted from host-stamped frames, s (default: one "
        "frame period; hardware-stamped RealSense frames do not need it)",
    )  # fmt: skip
    p.add_argument(
        "--camera-timeout", type=float, default=2.0,
        help="seconds without a frame before the camera is reported failed",
    )  # fmt: skip
    p.add_argument("--duration", type=float, default=None, help="seconds of control")
    p.add_argument(
        "--mic-latency", type=float, default=None,
        help="calibrated audio-vs-camera latency in seconds, written into recorded episodes "
        "(training ends each audio window there); default: a replayed episode's, else 0",
    )  # fmt: skip
    p.add_argument(
        "--safety", type=Path, default=None,
        help="JSON file of SafetyConfig fields overriding the defaults (docs/client.md)",
    )  # fmt: skip


def _mic_latency(args: argparse.Namespace, sensors: SensorSource) -> float:
    """--mic-latency, else the sensors' own calibration (a replayed episode's), else 0."""
    if args.mic_latency is not None:
        return float(args.mic_latency)
    return float(getattr(sensors, "mic_latency_s", 0.0) or 0.0)


def _int_list(text: str | None, name: str) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise ValueError(f"{name} must be comma-separated integers, got {text!r}") from None


def _camera(spec: str, clock: Clock, args: argparse.Namespace | None = None) -> SensorSource | None:
    kind, _, arg = spec.partition(":")
    timing = {}
    if args is not None:
        timing = {
            "capture_latency_s": args.camera_latency,
            "no_frame_timeout_s": args.camera_timeout,
        }
    if kind == "none":
        return None
    if kind == "opencv":
        from client.sources.camera import OpenCVCamera

        return OpenCVCamera(int(arg) if arg.isdigit() else (arg or 0), clock=clock, **timing)
    if kind == "realsense":
        from client.sources.camera import RealSenseCamera

        return RealSenseCamera(serial=arg or None, clock=clock, **timing)
    raise ValueError(f"--camera must be none, opencv[:INDEX] or realsense[:SERIAL], got {spec!r}")


def _safety_config(args: argparse.Namespace):
    """SafetyConfig from `--safety limits.json` (defaults otherwise)."""
    import json

    from client.safety import SafetyConfig

    path = getattr(args, "safety", None)
    if path is None:
        return SafetyConfig()
    return SafetyConfig.from_dict(json.loads(Path(path).read_text()))


def build_rig(args: argparse.Namespace) -> Rig:
    """Arm, sensors and the clock they share (simulated time for the simulator)."""
    robot = getattr(args, "robot", None)
    if args.arm == "sim":
        if robot not in (None, "fr3"):
            raise ValueError("--arm sim simulates an FR3: --robot must be fr3")
        from client.sim.tasks import make_task

        task = make_task(args.task, realtime=args.realtime)
        task.reset(args.seed, args.setting)
        return Rig(task.arm, task.sensors, task.clock, task.arm.tool, task, not args.realtime)

    from client.clocks import WallClock

    clock = WallClock()
    if args.arm == "franka":
        if not args.franka_host:
            raise ValueError("--arm franka needs --franka-host")
        from client.arms.franka import FrankaArm

        arm: Arm = FrankaArm(
            args.franka_host,
            clock=clock,
            mode=args.franka_mode,
            dynamics_factor=args.dynamics_factor,
            robot=robot or "fr3",
            safety_config=_safety_config(args),
        )
        tool = arm.tool
    else:
        from client.arms.kinematic import KinematicArm
        from client.kinematics import FRANKA_HAND_TCP

        arm = KinematicArm(clock, tool=FRANKA_HAND_TCP, robot=robot or "panda")
        tool = FRANKA_HAND_TCP

    if args.replay is not None:
        from client.sources.replay import EpisodeReplay

        sensors: SensorSource = EpisodeReplay(args.replay, clock)
    else:
        camera = _camera(args.camera, clock, args)
        if args.audio_device is not None:
            from client.sources.audio import SoundDeviceAudio

            dev = int(args.audio_device) if args.audio_device.isdigit() else args.audio_device
            inputs = _int_list(args.input_channels, "--input-channels")
            audio: SensorSource = SoundDeviceAudio(
                device=dev,
                channels=len(inputs) if inputs is not None else args.audio_channels,
                rate_hz=args.audio_rate,
                dtype=args.audio_dtype,
                clock=clock,
                input_channels=inputs,
            )
        else:
            audio = _NoSensors(args.audio_rate, args.audio_channels, args.audio_dtype)
        if camera is None:
            sensors = audio
        else:
            from client.sources import CombinedSensors

            sensors = CombinedSensors(audio, camera)
    return Rig(arm, sensors, clock, tool)


def _safety(rig: Rig, args: argparse.Namespace):
    from client.safety import SafetyLayer

    config = _safety_config(args)
    if rig.task is not None and getattr(args, "safety", None) is None:
        config = rig.task.safety_config()  # the simulated task's contact limits
    safety = SafetyLayer(rig.arm, rig.clock, config, tool=rig.tool)
    if not rig.simulated_time:
        # A hung main loop (network, a stuck device) must still get the arm held.
        safety.start_watchdog_thread()
    return safety


CHANNEL_CHECK_S = 1.25  # the health check's 1 s window and one refresh (docs/sources.md)


def _channel_mask(args: argparse.Namespace, sensors: SensorSource) -> list[bool] | None:
    """The session's channel mask: --channel-mask, else (live audio capture only) the
    microphones the health check finds dead left out, after a short listen."""
    if args.channel_mask is not None:
        values = _int_list(args.channel_mask, "--channel-mask")
        if len(values) != int(sensors.audio_channels) or not any(values):
            raise ValueError(
                f"--channel-mask needs {sensors.audio_channels} entries, not all 0, got "
                f"{args.channel_mask!r}"
            )
        return [bool(v) for v in values]
    if args.no_auto_channel_mask or getattr(args, "audio_device", None) is None:
        return None
    deadline = time.monotonic() + CHANNEL_CHECK_S
    while time.monotonic() < deadline:
        sensors.poll()  # listening only: nothing is streamed or recorded yet
        time.sleep(0.05)
    mask = getattr(sensors, "suggested_channel_mask", None)
    health = getattr(sensors, "channel_health", None) or []
    for h in health:
        log.info("microphone %s", h.describe())
    if mask is not None and not all(mask):
        log.warning("leaving dead microphones out of the channel mask: %s", mask)
        return list(mask)
    return None


def cmd_run(args: argparse.Namespace) -> int:
    from client.runner import StatusLine, finish_recording, open_writer, run_policy
    from client.safety import SafetyStopError
    from client.stream import StreamClient

    token = args.token if args.token is not None else os.environ.get("HT_TOKEN")
    rig = build_rig(args)
    safety = _safety(rig, args)
    s = rig.sensors
    mask = _channel_mask(args, s)
    stream = StreamClient(
        args.server,
        audio_rate_hz=int(s.audio_rate_hz),
        audio_channels=int(s.audio_channels),
        audio_dtype=str(s.audio_dtype),
        camera_rate_hz=float(s.camera_rate_hz),
        token=token,
        robot_id=args.robot_id,
        mic_latency_s=_mic_latency(args, s),
        channel_mask=mask,
    ).start()
    writer = None
    live = None
    code = 0
    try:
        if args.rerun is not None:
            from client.rerun_live import LiveRecording

            live = LiveRecording(args.rerun, audio_rate_hz=s.audio_rate_hz)
        deadline = time.monotonic() + args.connect_timeout
        while not (stream.wait_connected(0.1) or STOP() or time.monotonic() > deadline):
            if stream.fatal_error is not None:
                break
        if STOP():
            return 130
        if not stream.connected:
            reason = stream.fatal_error or f"no session within {args.connect_timeout} s"
            print(
                f"ht-client: cannot reach the policy server at {args.server}: {reason}",
                file=sys.stderr,
            )
            return 2
        welcome = stream.welcome or {}
        if welcome.get("default_bundle"):
            log.warning("the server runs its built-in default bundle: plumbing only, not a policy")
        h = args.h if args.h is not None else int(welcome.get("h", 2))
        rate = float(welcome.get("control_rate_hz", rig.arm.control_rate_hz))
        if abs(rate - rig.arm.control_rate_hz) > 1e-6:
            raise ValueError(
                f"the bundle's control rate {rate} Hz differs from the arm's "
                f"{rig.arm.control_rate_hz} Hz"
            )
        if args.record is not None:
            writer = open_writer(
                args.record,
                s,
                task=args.task,
                setting=args.setting,
                control_rate_hz=rig.arm.control_rate_hz,
                mic_latency_s=_mic_latency(args, s),
                metadata={
                    "source": "ht-client run",
                    "arm": args.arm,
                    "server": args.server,
                    "bundle_id": welcome.get("bundle_id"),
                    "h": h,
                    "safety": safety.config.to_dict(),
                },
            )

        def should_stop() -> bool:
            return STOP() or (rig.task is not None and rig.task.done())

        stats = run_policy(
            safety,
            s,
            rig.clock,
            stream,
            h=h,
            duration_s=args.duration,
            writer=writer,
            stream=stream,
            sync=rig.simulated_time,
            should_stop=should_stop,
            status=None if args.quiet else StatusLine(),
            live=live,
        )
        success = reward = None
        if STOP():
            code = 130
        elif rig.task is not None:
            success, reward = bool(rig.task.success()), float(rig.task.reward())
            print(f"task {args.task}: success {success}, reward {reward:.3f}")
        print(
            f"executed {stats.executed} actions in {stats.ticks} ticks; dropped "
            f"{stats.dropped_due + stats.dropped_late}; stale replies "
            f"{stats.stale_replies + stream.stats.stale_replies}; safety interventions "
            f"{safety.intervention_count} {dict(safety.interventions)}"
        )
        if writer is not None:
            print(f"recorded {finish_recording(writer, success, reward)}")
            writer = None
    except KeyboardInterrupt:
        code = 130
    except SafetyStopError as exc:
        print(f"ht-client: safety stop: {exc}", file=sys.stderr)
        code = 3
    finally:
        safety.stop("ht-client run finished")
        stream.close()
        if live is not None:
            live.close()
        if writer is not None:
            # Stopped by the safety layer or forced: keep what was recorded if it is consistent.
            try:
                kept = finish_recording(writer, None if code == 130 else False)
                print(f"recorded (incomplete run) {kept}")
            except Exception as exc:
                writer.abort()
                print(f"ht-client: recording discarded: {exc}", file=sys.stderr)
        rig.close()
    return code


def cmd_record(args: argparse.Namespace) -> int:
    from client.runner import StatusLine, finish_recording, open_writer, run_teleop
    from client.safety import SafetyStopError
    from client.teleop import KEY_HELP, make_teleop

    if args.arm == "sim":
        args.realtime = True  # a person is driving: simulated time must follow the wall clock
    rig = build_rig(args)
    safety = _safety(rig, args)
    teleop = make_teleop(args.teleop)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.name or f"{args.task}_{time.strftime('%Y%m%d-%H%M%S')}.h5"
    writer = open_writer(
        out / name,
        rig.sensors,
        task=args.task,
        setting=args.setting,
        control_rate_hz=rig.arm.control_rate_hz,
        mic_latency_s=_mic_latency(args, rig.sensors),
        metadata={
            "source": "ht-client record",
            "teleop": args.teleop,
            "arm": args.arm,
            "safety": safety.config.to_dict(),
        },
    )
    if args.teleop == "keyboard":
        print(KEY_HELP, file=sys.stderr)
    code = 0
    success: bool | None = None
    try:
        steps = run_teleop(
            safety,
            rig.sensors,
            rig.clock,
            teleop,
            writer=writer,
            duration_s=args.duration,
            status=None if args.quiet else StatusLine(),
            should_stop=STOP,
        )
        success = teleop.success
        if STOP():
            success, code = None, 130
        elif rig.task is not None:
            success = bool(rig.task.success())
        print(f"recorded {steps} steps: {finish_recording(writer, success)}")
    except KeyboardInterrupt:  # a second signal: the episode may be cut mid-step
        writer.abort()
        code = 130
    except SafetyStopError as exc:
        print(f"ht-client: safety stop: {exc}", file=sys.stderr)
        print(f"kept {finish_recording(writer, False)}")
        code = 3
    except BaseException:
        writer.abort()
        raise
    finally:
        teleop.close()
        safety.stop("recording finished")
        rig.close()
    return code


def cmd_devices(args: argparse.Namespace) -> int:
    from client.sources.audio import list_input_devices

    try:
        devices = list_input_devices()
    except RuntimeError as exc:
        print(f"ht-client: {exc}", file=sys.stderr)
        return 2
    for d in devices:
        print(
            f"{d['index']:3d}  {d['name']}  in {d['max_input_channels']} ch, "
            f"default {d['default_samplerate']:.0f} Hz"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ht-client", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a served policy on an arm")
    _add_rig_args(run)
    run.add_argument("--server", required=True, help="ws://HOST:PORT/v1/stream")
    run.add_argument("--token", default=None, help="bearer token (default: $HT_TOKEN)")
    run.add_argument("--robot-id", default=None)
    run.add_argument("--h", type=int, default=None, help="fresh actions per chunk")
    run.add_argument("--record", type=Path, default=None, help="write the episode here (.h5)")
    run.add_argument(
        "--rerun", default=None, metavar="FILE.rrd|URL",
        help="log the run live to rerun: an .rrd file, or a viewer (rerun+http://HOST:9876/proxy)",
    )  # fmt: skip
    run.add_argument("--connect-timeout", type=float, default=10.0)
    run.add_argument("--quiet", action="store_true", help="no status line")
    run.set_defaults(func=cmd_run)

    rec = sub.add_parser("record", help="record a teleoperated demonstration")
    _add_rig_args(rec)
    rec.add_argument("--teleop", choices=("keyboard", "spacemouse"), required=True)
    rec.add_argument("--out", required=True, help="folder for the episode file")
    rec.add_argument("--name", default=None, help="file name (default: task + timestamp)")
    rec.add_argument("--quiet", action="store_true")
    rec.set_defaults(func=cmd_record)

    dev = sub.add_parser("devices", help="list audio input devices")
    dev.set_defaults(func=cmd_devices)
    return parser


class StopRequest:
    """Ctrl-C / SIGTERM set a flag the control loops check every tick, so the arm is stopped
    and the episode finished between two steps, never with an exception thrown into the middle
    of a write. A second signal forces a KeyboardInterrupt."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None

    def __call__(self) -> bool:
        return self.event.is_set()

    def handle(self, signum: int, frame: Any) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt(f"signal {signum} (second)")
        self.signum = signum
        self.event.set()

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.handle)
            signal.signal(signal.SIGTERM, self.handle)


STOP = StopRequest()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    STOP.event.clear()
    STOP.install()
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except (ValueError, RuntimeError) as exc:
        print(f"ht-client: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
