"""Scale-out for live robots: two real `uvicorn ht_service:app` replicas on 127.0.0.1 behind a
real HAProxy run with the config `ht serve haproxy-config` generates, and the real streaming
client. Affinity (one robot's connections, WebSocket and HTTP, reach one replica; different
robots spread over both), then the replica holding the session is SIGKILLed mid-stream and the
client must get chunks from the other one within a bounded time, with every request it made
answered; then the other one hangs and HAProxy's health checks must close its session
(docs/serving.md, *Scale-out*)."""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from live_service import free_port

from client.clocks import WallClock
from client.sources.replay import EpisodeReplay
from client.stream import AFFINITY_HEADER, REPLICA_HEADER, StreamClient, affinity_key
from ht_service.scale.haproxy import HAProxyOptions, parse_replicas, render_config, server_status

HAPROXY = shutil.which("haproxy")
needs_haproxy = pytest.mark.skipif(
    HAPROXY is None,
    reason="the haproxy binary is not installed (Debian's haproxy package; "
    "scripts/install-system-deps.sh installs it)",
)
REPO = Path(__file__).resolve().parents[1]
FAILOVER_BOUND_S = 5.0  # SIGKILL -> first chunk from the other replica


def test_config_generator_validates_its_input() -> None:
    reps = parse_replicas("127.0.0.1:8001, b=10.0.0.2:8002,[::1]:8003")
    assert [(r.name, r.address) for r in reps] == [
        ("replica0", "127.0.0.1:8001"),
        ("b", "10.0.0.2:8002"),
        ("replica2", "[::1]:8003"),
    ]
    text = render_config(reps, HAProxyOptions(token_env="HT_TOKEN", check_interval_ms=300))
    assert f"balance hdr({AFFINITY_HEADER})" in text and "hash-type consistent" in text
    assert "uri /readyz" in text and 'hdr Authorization "Bearer ${HT_TOKEN}"' in text
    assert "timeout tunnel 3600s" in text and "inter 300ms" in text
    assert "option forwardfor" in text  # the replica sees the robot's address, not the proxy's
    assert "    server b 10.0.0.2:8002 check" in text
    for bad, msg in [
        ("", "no replicas"),
        ("127.0.0.1", "expected host:port"),
        ("127.0.0.1:70000", "port must be 1..65535"),
        ("a=127.0.0.1:1,a=127.0.0.1:2", "names must be unique"),
        ("127.0.0.1:1,127.0.0.1:1", "listed twice"),
        ("bad name=127.0.0.1:1", "name must be"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_replicas(bad)
    with pytest.raises(ValueError, match="token_env"):
        render_config(reps, HAProxyOptions(token_env="HT TOKEN"))


def test_affinity_key_is_a_stable_header_value() -> None:
    assert affinity_key("panda-left") == "panda-left"
    odd = affinity_key("bras gauche é\r\nX-Evil: 1")  # not a header token: a digest, stable
    assert odd == affinity_key("bras gauche é\r\nX-Evil: 1") and odd.startswith("sha256-")
    assert odd.isascii() and " " not in odd and len(odd) == 7 + 32
    assert affinity_key(None) != affinity_key(None)  # one random id per client object
    c = StreamClient("ws://127.0.0.1:9/v1/stream", audio_rate_hz=16000, audio_channels=1,
                     audio_dtype="int16", camera_rate_hz=30.0)  # fmt: skip
    assert c.affinity_key.startswith("anon-") and len(c.affinity_key) == 5 + 32


class _FlakyServer:
    """A WebSocket server on 127.0.0.1 that welcomes each hello and closes the connection
    `hold_s` later (a replica dying over and over); records when each connection came and went."""

    def __init__(self, hold_s: float) -> None:
        import asyncio
        import threading

        self.hold_s, self.events = hold_s, []  # ("open" | "close", monotonic time)
        self.port = free_port()
        self._loop = asyncio.new_event_loop()
        started = threading.Event()

        async def handler(ws) -> None:
            from ht_service import wire

            self.events.append(("open", time.monotonic()))
            await ws.recv()  # hello
            await ws.send(wire.pack({"type": "welcome", "protocol": 1, "session_id": "x"}))
            await asyncio.sleep(self.hold_s)
            self.events.append(("close", time.monotonic()))
            await ws.close(1011, "dying")

        async def main() -> None:
            from websockets.asyncio.server import serve

            self._stop = asyncio.Event()
            async with serve(handler, "127.0.0.1", self.port):
                started.set()
                await self._stop.wait()

        self._thread = threading.Thread(target=self._loop.run_until_complete, args=(main(),))
        self._thread.start()
        assert started.wait(10)

    def gaps(self) -> list[float]:
        """Seconds from each close to the next connection."""
        ev = list(self.events)
        return [b[1] - a[1] for a, b in itertools.pairwise(ev) if (a[0], b[0]) == ("close", "open")]

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def test_backoff_starts_afresh_after_a_healthy_session() -> None:
    """A robot that fails over again and again reconnects at once each time its session had
    been healthy; a server that drops sessions at once still gets an exponential backoff."""
    for hold_s, expect_fast in ((0.5, True), (0.02, False)):
        server = _FlakyServer(hold_s)
        client = StreamClient(
            f"ws://127.0.0.1:{server.port}/v1/stream", audio_rate_hz=16000, audio_channels=1,
            audio_dtype="int16", camera_rate_hz=30.0, backoff_initial_s=0.05, backoff_max_s=0.4,
        ).start()  # fmt: skip
        try:
            _until(lambda s=server: len(s.gaps()) >= 6, 15, "6 reconnects")
        finally:
            client.close()
            server.stop()
        gaps = server.gaps()[:6]
        if expect_fast:  # each healthy session's loss: 50 ms (+20 % jitter) and the handshake
            assert max(gaps) < 0.25, gaps
        else:  # 0.05, 0.1, 0.2, 0.4, 0.4, ...: the backoff grows to its maximum
            assert gaps[-1] >= 0.35 and gaps[-1] > 3 * gaps[0], gaps


@needs_haproxy
def test_generated_config_passes_haproxys_own_check(tmp_path) -> None:
    cfg = tmp_path / "haproxy.cfg"
    out = subprocess.run(
        [sys.executable, "-m", "ht_service.cli", "serve", "haproxy-config", "--replicas",
         "127.0.0.1:8001,127.0.0.1:8002", "--token-env", "HT_TOKEN", "--out", str(cfg)],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    check = subprocess.run(
        [HAPROXY, "-c", "-f", str(cfg)],
        capture_output=True, text=True, timeout=30, env={**os.environ, "HT_TOKEN": "x" * 16},
    )  # fmt: skip
    assert check.returncode == 0, check.stdout + check.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "ht_service.cli", "serve", "haproxy-config", "--replicas", "x"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert bad.returncode == 2 and "expected host:port" in bad.stderr


def _start_replica(port: int, log: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "HT_KEEP_WARM": "off",  # two replicas and the test share the machine's cores
        "HT_ORT_THREADS": "1",
        "HT_INFER_WORKERS": "1",
        "HT_CAPACITY": "4",
    }
    env.pop("HT_BUNDLE", None)  # the committed default bundle
    env.pop("HT_TOKEN", None)
    return subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "ht_service:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning"],
        cwd=REPO, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def _until(pred, timeout_s: float, what: str, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(Exception):
            if value := pred():
                return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _replica_of(http: httpx.Client, base: str, robot: str) -> str:
    r = http.get(f"{base}/v1/model", headers={AFFINITY_HEADER: robot})
    r.raise_for_status()
    assert r.headers[REPLICA_HEADER] == r.json()["serving"]["replica"]
    return r.headers[REPLICA_HEADER]


class _RobotLoop:
    """A robot at 30 Hz: sends its sensors, asks for a chunk whenever none is outstanding, and
    records each answer with the replica that served the connection."""

    def __init__(self, client: StreamClient, replay: EpisodeReplay, clock: WallClock) -> None:
        self.client, self.replay, self.clock = client, replay, clock
        self.answered: list[tuple[float, str, object]] = []  # (wall time, replica, chunk)
        self.failed: list[int] = []
        self.outstanding: int | None = None

    def run_until(self, done, timeout_s: float, what: str, ask: bool = True) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            assert time.monotonic() < deadline, f"timed out after {timeout_s} s: {what}"
            self.client.send_packet(self.replay.poll())
            if self.outstanding is None and ask:
                self.outstanding = self.client.request(self.clock.now())
            for chunk in self.client.poll():
                assert chunk.request_id == self.outstanding
                self.answered.append((time.monotonic(), self.client.stats.replicas[-1], chunk))
                self.outstanding = None
            for rid in self.client.take_failed():
                assert rid == self.outstanding
                self.failed.append(rid)
                self.outstanding = None
            time.sleep(1 / 30)


@pytest.fixture
def episode(tmp_path_factory) -> Path:
    from ht_service.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=7, n_steps=450)[0]


@needs_haproxy
def test_robot_affinity_and_failover_when_its_replica_is_killed(tmp_path, episode) -> None:
    t_test = time.monotonic()
    ports = [free_port(), free_port()]
    procs = {p: _start_replica(p, tmp_path / f"replica{i}.log") for i, p in enumerate(ports)}
    haproxy = None
    client = None
    replay = None
    try:
        front = free_port()
        sock = tmp_path / "haproxy.sock"
        cfg = tmp_path / "haproxy.cfg"
        cfg.write_text(
            render_config(
                parse_replicas([f"127.0.0.1:{p}" for p in ports]),
                HAProxyOptions(
                    bind=f"127.0.0.1:{front}", check_interval_ms=250, stats_socket=str(sock)
                ),
            )
        )
        base = f"http://127.0.0.1:{front}"
        http = httpx.Client(timeout=5.0)
        for p in ports:
            _until(
                lambda p=p: http.get(f"http://127.0.0.1:{p}/readyz").status_code == 200,
                40,
                f"replica on port {p} ready",
                poll_s=0.2,
            )
        haproxy = subprocess.Popen(
            [HAPROXY, "-db", "-f", str(cfg)],
            stdout=(tmp_path / "haproxy.log").open("wb"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        _until(
            lambda: set(server_status(sock).values()) == {"UP"} and len(server_status(sock)) == 2,
            10,
            "HAProxy to see both replicas UP",
        )
        pid_of = {}  # replica id (host:pid) -> the process
        port_of = {}
        for p, proc in procs.items():
            rid = http.get(f"http://127.0.0.1:{p}/v1/model").json()["serving"]["replica"]
            assert rid.endswith(f":{proc.pid}")
            pid_of[rid], port_of[rid] = proc, p

        # Affinity over HTTP: each robot id always reaches one replica; the ids spread over both.
        home = {}
        for k in range(12):
            seen = {_replica_of(http, base, f"robot-{k}") for _ in range(3)}
            assert len(seen) == 1, f"robot-{k} reached {seen}"
            home[f"robot-{k}"] = seen.pop()
        assert set(home.values()) == set(pid_of), "the hash sent every robot to one replica"

        robot = "panda-left"
        expected = _replica_of(http, base, robot)
        clock = WallClock()
        replay = EpisodeReplay(episode, clock, start_s=clock.now() - 2.5)
        m = replay.reader.meta

        def stream() -> StreamClient:
            return StreamClient(
                f"ws://127.0.0.1:{front}/v1/stream", audio_rate_hz=m["audio_rate_hz"],
                audio_channels=m["audio_channels"], audio_dtype=m["audio_dtype"],
                camera_rate_hz=m["camera_rate_hz"], robot_id=robot,
                backoff_initial_s=0.05, backoff_max_s=0.4,
            ).start()  # fmt: skip

        # Affinity over WebSocket: two short sessions of the robot land where its HTTP did.
        for _ in range(2):
            c = stream()
            try:
                assert c.wait_connected(10), c.fatal_error
                assert list(c.stats.replicas) == [expected]
            finally:
                c.close()

        client = stream()
        assert client.wait_connected(10), client.fatal_error
        robot_loop = _RobotLoop(client, replay, clock)
        robot_loop.run_until(lambda: len(robot_loop.answered) >= 15, 20, "15 chunks")
        assert {r for _, r, _ in robot_loop.answered} == {expected}
        os.kill(pid_of[expected].pid, signal.SIGKILL)
        kill_at = time.monotonic()
        robot_loop.run_until(
            lambda: any(t > kill_at and r != expected for t, r, _ in robot_loop.answered),
            20,
            "a chunk from the other replica",
        )
        robot_loop.run_until(lambda: time.monotonic() > kill_at + 1.5, 5, "a second more")
        first_after = next(a for a in robot_loop.answered if a[0] > kill_at)
        failover_s = first_after[0] - kill_at
        print(f"failover: SIGKILL -> first chunk from the other replica in {failover_s:.3f} s")
        survivor = first_after[1]
        assert survivor != expected and survivor in pid_of
        assert failover_s < FAILOVER_BOUND_S
        assert pid_of[expected].wait(5) == -signal.SIGKILL
        # Nothing accepted is lost: every request was answered by a chunk, none stale; the one
        # pending at the kill is re-sent to the new replica (on this machine it always was: the
        # reconnect took well under the 0.27 s after which it would be failed and asked afresh,
        # which a slower machine may see, so that outcome is allowed and counted, never silent).
        robot_loop.run_until(lambda: robot_loop.outstanding is None, 5, "the last answer", False)
        s = client.stats
        expired = s.expired_on_reconnect
        print(f"pending request expired at the failover: {expired}")
        assert expired in (0, 1) and len(robot_loop.failed) == expired
        assert s.requests == s.chunks + expired and s.chunks == len(robot_loop.answered)
        assert s.stale_replies == 0
        assert s.connects == 2 and s.disconnects == 1 and s.resent_messages > 0
        assert all(r == survivor for t, r, _ in robot_loop.answered if t > kill_at)
        # The new replica got the history re-sent: the first chunk there (the request that was
        # in flight at the kill) uses 4 frames spanning the offsets (1.5 s at 30 Hz) and a
        # complete audio window.
        chunk = first_after[2]
        assert chunk.frame_times_s[-1] - chunk.frame_times_s[0] == pytest.approx(1.5, abs=0.05)
        assert chunk.audio_gap_fraction == pytest.approx(0.0, abs=1e-6)
        assert server_status(sock)[f"replica{ports.index(port_of[expected])}"] == "DOWN"
        assert _replica_of(http, base, robot) == survivor

        # The survivor hangs (SIGSTOP: its sockets stay open, nothing answers): its health checks
        # fail and HAProxy closes its sessions (on-marked-down shutdown-sessions). With both
        # replicas gone for a while the request pending then is older than a new session can
        # rebuild, so it is failed (the robot asks afresh) rather than answered from a truncated
        # window; a replica started again on the first port takes the robot.
        n_before = len(robot_loop.answered)
        os.kill(pid_of[survivor].pid, signal.SIGSTOP)
        hung_at = time.monotonic()
        robot_loop.run_until(lambda: not client.connected, 10, "HAProxy to drop the hung one")
        hang_s = time.monotonic() - hung_at
        print(f"hung replica: session closed by HAProxy after {hang_s:.2f} s")
        assert hang_s < 5.0
        assert server_status(sock)[f"replica{ports.index(port_of[survivor])}"] == "DOWN"
        dead_port = port_of[expected]
        procs[dead_port] = _start_replica(dead_port, tmp_path / "replica-restarted.log")
        robot_loop.run_until(
            lambda: len(robot_loop.answered) >= n_before + 5, 40, "chunks from the restarted one"
        )
        robot_loop.run_until(lambda: robot_loop.outstanding is None, 5, "the last answer", False)
        back = robot_loop.answered[n_before]
        assert back[1].endswith(f":{procs[dead_port].pid}")
        assert s.expired_on_reconnect == expired + 1 and len(robot_loop.failed) == expired + 1
        assert s.requests == s.chunks + len(robot_loop.failed)
        assert back[2].frame_times_s[-1] - back[2].frame_times_s[0] == pytest.approx(1.5, abs=0.05)
        assert back[2].observation_time_s > clock.now() - 1.0
        assert time.monotonic() - t_test < 60
    finally:
        if client is not None:
            client.close()
        if replay is not None:
            replay.close()
        if haproxy is not None:
            haproxy.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                haproxy.wait(5)
        for proc in procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGCONT)  # the hung one, so it can take SIGTERM
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10)
