"""A real policy server per bundle: `uvicorn ht_service:app` in a subprocess on 127.0.0.1, on a
free port, configured only through its documented environment (HT_BUNDLE, ...), as a user would
run it. The pipeline evaluates through it exactly as a robot would."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

__all__ = ["ServedBundle", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    """A port the OS reports free on `host` (bind to 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ServedBundle:
    """Context manager: start uvicorn serving `bundle`, wait until /readyz answers 200 and
    /v1/model names the bundle's variant, stop it (SIGTERM, then SIGKILL) on exit."""

    def __init__(
        self,
        bundle: str | Path,
        *,
        log_path: str | Path | None = None,
        threads: int = 1,
        ready_timeout_s: float = 120.0,
        extra_env: dict[str, str] | None = None,
    ) -> None:
        self.bundle = Path(bundle).resolve()
        if not (self.bundle / "manifest.json").is_file():
            raise FileNotFoundError(f"bundle {str(bundle)!r} has no manifest.json")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.log_path = Path(log_path) if log_path is not None else None
        self.threads = int(threads)
        self.ready_timeout_s = float(ready_timeout_s)
        self.extra_env = dict(extra_env or {})
        self.port: int | None = None
        self.proc: subprocess.Popen | None = None
        self.model: dict | None = None
        self.startup_s: float | None = None
        self._log = None

    @property
    def url(self) -> str:
        if self.port is None:
            raise RuntimeError("server not started")
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> ServedBundle:
        import httpx

        env = dict(os.environ)
        env.pop("HT_TOKEN", None)
        env.pop("HT_TOKEN_FILE", None)
        env.update(
            {
                "HT_BUNDLE": str(self.bundle),
                "HT_INFER_WORKERS": "1",
                "HT_ORT_THREADS": str(self.threads),
                "OMP_NUM_THREADS": str(self.threads),
                **self.extra_env,
            }
        )
        t0 = time.monotonic()
        for _attempt in range(3):  # a port taken between free_port() and bind: try another
            self.port = free_port()
            cmd = [
                sys.executable, "-m", "uvicorn", "ht_service:app",
                "--host", "127.0.0.1", "--port", str(self.port),
                "--log-level", "warning", "--no-access-log",
            ]  # fmt: skip
            if self.log_path is not None:
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
                self._log = open(self.log_path, "ab")  # noqa: SIM115 (closed in stop())
            out = self._log if self._log is not None else subprocess.DEVNULL
            self.proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
            deadline = time.monotonic() + self.ready_timeout_s
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    break
                try:
                    r = httpx.get(self.url + "/readyz", timeout=5)
                except httpx.TransportError:
                    time.sleep(0.2)
                    continue
                if r.status_code == 200:
                    self.model = httpx.get(self.url + "/v1/model", timeout=10).json()
                    self.startup_s = time.monotonic() - t0
                    self._check_model()
                    return self
                time.sleep(0.2)
            rc = self.proc.poll()
            self.stop()
            if rc is None:
                raise RuntimeError(
                    f"uvicorn serving {self.bundle} not ready after {self.ready_timeout_s} s"
                    f" (log: {self.log_path})"
                )
        raise RuntimeError(
            f"uvicorn serving {self.bundle} exited during start-up (log: {self.log_path})"
        )

    def _check_model(self) -> None:
        """The server really serves this bundle, not the default one."""
        import json

        manifest = json.loads((self.bundle / "manifest.json").read_text())
        text = json.dumps(self.model)
        if manifest.get("variant") and manifest["variant"] not in text:
            self.stop()
            raise RuntimeError(
                f"the server at {self.url} does not report variant {manifest['variant']!r} "
                f"of {self.bundle}"
            )

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> ServedBundle:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
