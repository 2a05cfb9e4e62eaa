"""Shared set-up for the tests that run the real service under uvicorn on 127.0.0.1 and stop
and restart it on the same port (the client's and the simulator's closed-loop tests)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from ht_service.evidence.server import free_port as free_port  # the tests' one

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "ht_service/data/default_bundle"


def default_or_tiny_bundle(tmp_path_factory, seed: int) -> Path | None:
    """The committed default bundle when there is one (None: no torch needed), else a tiny one."""
    if (DEFAULT_BUNDLE / "manifest.json").exists():
        return None
    pytest.importorskip("torch", reason="building a test bundle needs torch")
    from server_helpers import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("b") / "bundle", seed=seed)[3]


class Uvicorn:
    """The service on a fixed loopback port, so it can be stopped and started again there."""

    def __init__(self, bundle: Path | None, port: int, token: str | None = None) -> None:
        self.bundle, self.port, self.token = bundle, port, token
        self._server = None
        self._thread: threading.Thread | None = None

    def start(self) -> Uvicorn:
        import uvicorn
        from server_helpers import wait_ready

        from ht_service.server.app import create_app
        from ht_service.server.settings import Settings

        app = create_app(Settings(bundle=self.bundle, token=self.token))
        config = uvicorn.Config(
            app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, daemon=True)
        self._thread.start()
        t0 = time.monotonic()
        while not self._server.started:
            assert self._thread.is_alive() and time.monotonic() - t0 < 60, "uvicorn did not start"
            time.sleep(0.01)
        wait_ready(self.url, token=self.token)
        return self

    def stop(self) -> None:
        self._server.should_exit = True
        self._server.force_exit = True
        self._thread.join(10)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"
