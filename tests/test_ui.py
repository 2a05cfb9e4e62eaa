"""The live page (``/ui``, ``/ui/api/live``; docs/viewing.md) against the real service under
uvicorn on 127.0.0.1 with a real streaming session: a StreamClient replaying a synthetic
episode. The browser test drives Debian's headless Chromium with selenium and is skipped where
either is missing (scripts/install-system-deps.sh installs them)."""

from __future__ import annotations

import base64
import contextlib
import io
import os
import shutil
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from live_service import default_or_tiny_bundle

from ht_service.episodes import EpisodeReader

TOKEN = "ui-test-token-456"


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    from ht_service.synthetic import write_synthetic_dataset

    # 30 s of sensors: longer than every test here streams
    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=7, n_steps=900)[0]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from fastapi import Depends
    from server_helpers import serve_in_thread, wait_ready

    from ht_service.server.app import create_app
    from ht_service.server.settings import Settings
    from ht_service.server.ui import install_ui

    bundle = default_or_tiny_bundle(tmp_path_factory, seed=3)
    app = create_app(Settings(bundle=bundle, token=TOKEN))
    state = app.state.ht
    install_ui(app, state, Depends(state.http_auth))  # a no-op once app.py installs it itself
    with serve_in_thread(app) as url:
        wait_ready(url, token=TOKEN)
        yield url, app


class Streamer:
    """A robot streaming a replayed episode and asking for a chunk every ``period_s``."""

    def __init__(self, url: str, episode: Path, period_s: float = 0.07) -> None:
        from client.clocks import WallClock
        from client.sources.replay import EpisodeReplay
        from client.stream import StreamClient

        self.clock = WallClock()
        self.replay = EpisodeReplay(episode, self.clock, start_s=self.clock.now() - 2.5)
        m = self.replay.reader.meta
        self.client = StreamClient(
            url.replace("http://", "ws://") + "/v1/stream",
            audio_rate_hz=m["audio_rate_hz"], audio_channels=m["audio_channels"],
            audio_dtype=m["audio_dtype"], camera_rate_hz=m["camera_rate_hz"],
            token=TOKEN, robot_id="ui-test-robot", mic_latency_s=m["mic_latency_s"],
        )  # fmt: skip
        self.period_s = period_s
        self.chunks = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Streamer:
        self.client.start()
        assert self.client.wait_connected(10), self.client.fatal_error
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.client.send_packet(self.replay.poll())
            self.client.request(self.clock.now())
            self.chunks += len(self.client.poll())
            self._stop.wait(self.period_s)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)
        self.client.close()
        self.replay.close()


def _live(url: str, **params) -> dict:
    r = httpx.get(
        url + "/ui/api/live",
        params=params,
        headers={"Authorization": f"Bearer {TOKEN}"},
        timeout=10,
    )
    assert r.status_code == 200, r.text
    return r.json()


def _wait_detail(url: str, pred, timeout_s: float = 20.0, **params) -> dict:
    deadline = time.monotonic() + timeout_s
    snap: dict = {}
    while time.monotonic() < deadline:
        snap = _live(url, **params)
        sel = snap.get("selected")
        if sel and pred(sel):
            return snap
        time.sleep(0.1)
    raise AssertionError(f"the live endpoint never showed it: {snap.get('selected')}")


def test_page_and_endpoint_need_the_token(service) -> None:
    url, _ = service
    assert httpx.get(url + "/healthz").status_code == 200
    page = httpx.get(url + "/ui")
    assert page.status_code == 401 and "<form" in page.text and "HT_TOKEN" in page.text
    for path in ("/ui/api/live", "/ui/static/app.js", "/ui/static/index.html"):
        assert httpx.get(url + path).status_code == 401, path
        bad = httpx.get(url + path, headers={"Authorization": "Bearer nope"})
        assert bad.status_code == 401, path
        assert httpx.get(url + path, cookies={"ht_ui_token": "nope"}).status_code == 401, path
    ok = httpx.get(url + "/ui", headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok.status_code == 200 and "<canvas" in ok.text
    assert "http" not in ok.text.replace("http-equiv", "")  # no CDN: every asset is local
    assert httpx.post(url + "/ui/login", data={"token": "nope"}).status_code == 401
    with httpx.Client(base_url=url) as c:
        r = c.post("/ui/login", data={"token": TOKEN})
        assert r.status_code == 303 and r.headers["location"] == "/ui"
        assert "httponly" in r.headers["set-cookie"].lower()
        assert c.get("/ui").status_code == 200
        assert c.get("/ui/static/app.js").status_code == 200
        assert c.get("/ui/api/live").json()["server"]["max_sessions"] >= 1
    assert httpx.get(url + "/ui/static/../app.py").status_code in (401, 404)


def test_live_endpoint_shows_what_a_session_hears_sees_and_does(service, episode) -> None:
    url, app = service
    state = app.state.ht
    with Streamer(url, episode) as s:
        snap = _wait_detail(
            url,
            lambda d: d["chunk"] and d["spectrogram"] and all(f["src"] for f in d["frames"]),
        )
        sid = snap["selected"]["session_id"]
        assert s.client.welcome["session_id"] == sid
        assert any(r["session_id"] == sid and r["open"] for r in snap["sessions"])
        server = snap["server"]
        assert server["ready"] and server["sessions"] >= 1 and server["admission"] == "open"
        assert (server["default_bundle_warning"] is not None) == state.default_bundle
        d = snap["selected"]
        policy = state.policy
        actions = np.asarray(d["chunk"]["actions"], dtype=np.float64)
        assert actions.shape == (policy.horizon, 6) and np.all(np.isfinite(actions))
        assert len(d["frames"]) == len(policy.frame_offsets)
        assert [f["offset"] for f in d["frames"]] == list(policy.frame_offsets)
        for f in d["frames"]:
            assert f["src"].startswith("data:image/jpeg;base64,")
        spec = d["spectrogram"]
        t_bins, f_bins = policy.frontend_config.shape[1:]
        assert (spec["t"], spec["f"]) == (t_bins, f_bins)
        # the window shown is the model's: the frontend on the recording, ending where the
        # chunk says its window ended (quantised to 8 bits for the page)
        from ht_service import frontend as fe

        with EpisodeReader(episode) as r:
            row = spec["end_sample"] - r.first_sample_counter
            ref = fe.spectrogram_batch(
                r.audio_for_frontend(policy.frontend_config),
                r.meta["audio_rate_hz"],
                policy.frontend_config,
                [row],
            )[0, 0]
        shown = np.frombuffer(base64.b64decode(spec["data"]), np.uint8).reshape(t_bins, f_bins)
        shown = spec["min"] + shown / 255.0 * (spec["max"] - spec["min"])
        tol = (spec["max"] - spec["min"]) / 255.0 + 1e-3 * np.ptp(ref)
        assert np.abs(shown - ref).max() <= tol + 1e-6
        lat = _wait_detail(url, lambda d: d["counts"]["chunks"] >= 10, session=sid)["selected"]
        assert lat["latency"]["p50_ms"] > 0 and len(lat["latency"]["t"]) >= 10
        assert lat["counts"]["audio_blocks"] > 0 and lat["counts"]["superseded"] >= 0
        assert lat["hello"]["audio_channels"] == 4 and lat["robot_id"] == "ui-test-robot"
        assert lat["admission"] == "admitted"
        if getattr(state, "capacity", None) is not None:  # the admission controller reports
            assert snap["server"]["capacity"]["budget_worker_s_per_s"] > 0
            assert 0 < lat["demand_fraction"] <= 1
    closed = _wait_detail(url, lambda d: not d["open"], session=sid)["selected"]
    assert closed["session_id"] == sid and closed["chunks"] >= 10


def test_a_refused_session_is_listed_with_its_reason(tmp_path_factory, episode) -> None:
    from fastapi import Depends
    from server_helpers import serve_in_thread, wait_ready
    from websockets.sync.client import connect

    from ht_service import wire
    from ht_service.server.app import create_app
    from ht_service.server.settings import Settings
    from ht_service.server.ui import install_ui

    bundle = default_or_tiny_bundle(tmp_path_factory, seed=3)
    app = create_app(Settings(bundle=bundle, token=TOKEN, max_sessions=1))
    install_ui(app, app.state.ht, Depends(app.state.ht.http_auth))
    with serve_in_thread(app) as url:
        wait_ready(url, token=TOKEN)
        _live(url)  # watched from the start
        with Streamer(url, episode):
            _wait_detail(url, lambda d: d["chunk"] is not None)
            ws_url = url.replace("http://", "ws://") + "/v1/stream"
            headers = {"Authorization": f"Bearer {TOKEN}"}
            hello = {"type": "hello", "protocol": 1, "audio_channels": 4, "audio_rate_hz": 32000,
                     "audio_dtype": "int16", "camera_rate_hz": 30.0}  # fmt: skip
            with (
                connect(ws_url, additional_headers=headers, open_timeout=10) as ws,
                contextlib.suppress(Exception),  # the server closes it: full
            ):
                ws.send(wire.pack(hello))
                ws.recv(timeout=10)
            snap = _live(url)
            assert snap["server"]["sessions"] == 1
            assert snap["server"]["admission"].startswith("full") or snap["server"]["capacity"]
            refused = [r for r in snap["sessions"] if r["admission"].startswith("refused")]
            assert len(refused) == 1 and "1013" in refused[0]["admission"], snap["sessions"]
            admitted = [r for r in snap["sessions"] if r["admission"] == "admitted"]
            assert len(admitted) == 1 and admitted[0]["open"]
            # the page shows the open session by default, not the refused one
            assert snap["selected"]["session_id"] == admitted[0]["session_id"]


def test_without_a_token_the_page_answers_loopback_clients(tmp_path_factory) -> None:
    from fastapi import Depends
    from server_helpers import serve_in_thread, wait_ready

    from ht_service.server.app import create_app
    from ht_service.server.settings import Settings
    from ht_service.server.ui import install_ui

    app = create_app(Settings(bundle=default_or_tiny_bundle(tmp_path_factory, seed=3)))
    install_ui(app, app.state.ht, Depends(app.state.ht.http_auth))
    assert install_ui(app, app.state.ht) is app.state.ht_ui  # installing twice is a no-op
    with serve_in_thread(app) as url:
        wait_ready(url)
        assert httpx.get(url + "/ui").status_code == 200
        assert httpx.get(url + "/", follow_redirects=True).url.path == "/ui"
        snap = httpx.get(url + "/ui/api/live").json()
        assert snap["sessions"] == [] and snap["selected"] is None and snap["server"]["ready"]


def test_unwatched_sessions_keep_no_audio_or_frames(service, episode) -> None:
    url, app = service
    registry = app.state.ht_ui
    registry.last_watched = -1e9
    with Streamer(url, episode) as s:
        deadline = time.monotonic() + 10
        while s.chunks < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        views = [v for v in registry.sessions.values() if v.closed is None]
        assert views and all(not v.audio and not v.frames for v in views)
        assert all(v.chunks >= 1 for v in views)  # chunk summaries are always kept


def _chromium() -> tuple[str, str] | None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


def _png_stats(png: bytes) -> tuple[float, np.ndarray]:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    return float(img.std()), img


def _changed(png0: bytes, png1: bytes) -> float:
    """Share of pixels that differ by more than 8 levels in some channel."""
    img0, img1 = _png_stats(png0)[1], _png_stats(png1)[1]
    if img0.shape != img1.shape:
        return 1.0
    return float(np.mean(np.any(np.abs(img0 - img1) > 8, axis=2)))


@pytest.mark.slow
def test_browser_draws_the_live_page(service, episode, tmp_path) -> None:
    found = _chromium()
    if found is None:
        pytest.skip("Debian's chromium and chromium-driver are not installed")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    url, _ = service
    opts = webdriver.ChromeOptions()
    opts.binary_location = found[0]
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1000", "--disable-extensions", "--no-first-run"):  # fmt: skip
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(found[1]), options=opts)
    driver.set_page_load_timeout(30)
    try:
        with Streamer(url, episode):
            driver.get(url + "/ui")  # the login form first: the page is behind the token
            driver.find_element(By.ID, "token").send_keys(TOKEN)
            driver.find_element(By.ID, "login").click()
            wait = WebDriverWait(driver, 30, poll_frequency=0.1)
            body = By.TAG_NAME, "body"

            def drawn(drv) -> bool:
                b = drv.find_element(*body)
                return b.get_attribute("data-spectrogram") == "drawn" and (
                    b.get_attribute("data-actions") == "drawn"
                )

            wait.until(drawn)
            n_frames = len(service[1].state.ht.policy.frame_offsets)
            wait.until(lambda drv: drv.execute_script(
                "const im = [...document.querySelectorAll('#frames img')];"
                "return im.length == arguments[0] && im.every(i => i.complete && i.naturalWidth)",
                n_frames))  # fmt: skip
            first = {
                k: driver.find_element(By.ID, k).screenshot_as_png for k in ("spec", "actions")
            }
            n0 = int(driver.find_element(*body).get_attribute("data-chunks"))
            wait.until(
                lambda drv: int(drv.find_element(*body).get_attribute("data-chunks")) >= n0 + 5
            )
            # the page redraws as chunks arrive: take the second screenshots until both panels
            # differ from the first (a loaded machine draws fewer chunks per second), 15 s at most
            deadline = time.monotonic() + 15.0
            while True:
                time.sleep(0.5)  # a poll or two after: the page has drawn the newer chunk
                second = {
                    k: driver.find_element(By.ID, k).screenshot_as_png for k in ("spec", "actions")
                }
                if time.monotonic() > deadline or all(
                    _changed(first[k], second[k]) > 0.005 for k in first
                ):
                    break
            page = driver.get_screenshot_as_png()
            warning = driver.find_element(By.ID, "warning")
            sessions = driver.find_elements(By.CSS_SELECTOR, "#sessions li.sel")
        for k in ("spec", "actions"):
            std0, img0 = _png_stats(first[k])
            std1, img1 = _png_stats(second[k])
            assert std0 > 10 and std1 > 10, f"{k} looks blank (std {std0:.1f}, {std1:.1f})"
            assert img0.shape == img1.shape
            changed = _changed(first[k], second[k])
            assert changed > 0.005, f"{k} did not change between screenshots ({changed:.4f})"
        assert sessions, "the streaming session is not selected in the list"
        assert warning.is_displayed() == (service[1].state.ht.default_bundle)
        out = tmp_path / "live-page.png"
        out.write_bytes(page)
        for k, png in second.items():
            (tmp_path / f"live-{k}.png").write_bytes(png)
        keep = os.environ.get("HT_UI_SCREENSHOT")  # e.g. docs/img/live-page.png
        if keep:
            Path(keep).write_bytes(page)
        assert out.stat().st_size > 10_000
    finally:
        driver.quit()
