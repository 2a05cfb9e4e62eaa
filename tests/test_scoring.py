"""Offline batch scoring: the HTTP jobs, `ht score` and the library agree, and match the errors
computed independently with the torch model."""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from server_helpers import make_tiny_bundle, serve_in_thread, wait_ready  # noqa: E402

from ht_service.cli import main as ht_main  # noqa: E402
from ht_service.episodes import EpisodeReader  # noqa: E402
from ht_service.frontend import FrontendConfig, spectrogram  # noqa: E402
from ht_service.imaging import preprocess  # noqa: E402
from ht_service.runtime import BundlePolicy, frame_indices  # noqa: E402
from ht_service.scoring import score_episodes  # noqa: E402
from ht_service.server.app import create_app  # noqa: E402
from ht_service.server.settings import Settings  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402

STRIDE = 4


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("root")
    eps = write_synthetic_dataset(root / "eps", 3, seed=21, n_steps=40, mic_latency_s=0.01)
    (root / "eps" / "broken.h5").write_bytes(b"not an hdf5 file")
    tiny = make_tiny_bundle(tmp_path_factory.mktemp("b") / "bundle", eps[:1], seed=6)
    return root, eps, tiny


@pytest.fixture(scope="module")
def server(data):
    root, _, tiny = data
    app = create_app(Settings(bundle=tiny[3], data_root=root))
    with serve_in_thread(app) as url:
        wait_ready(url)
        yield url


def _torch_step_errors(tiny, path: Path, steps: list[int]) -> np.ndarray:
    """err = pred[0] - action[t] for some steps, built by hand from the episode and torch."""
    net, cfg, norm, bundle = tiny
    fc = FrontendConfig.from_dict(json.loads((bundle / "manifest.json").read_text())["frontend"])
    r = EpisodeReader(path)
    cur, idx = frame_indices(r.frame_times_s, r.step_times_s[steps], cfg.frame_offsets, 30.0)
    out = []
    for k, t in enumerate(steps):
        end = r.sample_at_time(r.frame_times_s[cur[k]] + r.meta["mic_latency_s"])
        images = np.stack([preprocess(r.frame(int(i)), cfg.image) for i in idx[k]])[None]
        spec = spectrogram(r.audio[:end], r.meta["audio_rate_hz"], fc)[None]
        with torch.no_grad():
            pred = net(torch.from_numpy(images), torch.from_numpy(spec)).numpy()[0, 0]
        out.append(pred * norm.action_std + norm.action_mean - r.actions[t])
    return np.array(out)


def _wait_done(url: str, job_id: str) -> dict:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        st = httpx.get(f"{url}/v1/score/{job_id}").json()
        if st["status"] in ("done", "failed", "cancelled"):
            return st
        time.sleep(0.05)
    raise AssertionError("scoring job did not finish")


def test_library_scores_match_torch(data) -> None:
    _, eps, tiny = data
    policy = BundlePolicy(tiny[3])
    res = score_episodes(policy, eps[:1], stride=STRIDE)
    e = res.episodes[0]
    assert e.ok and e.steps == len(range(0, 40, STRIDE))
    steps = [0, 8, 36]
    ref = _torch_step_errors(tiny, eps[0], steps)
    rows = {int(s): k for k, s in enumerate(e.step_index)}
    got = np.array([e.pred[rows[s]] - e.target[rows[s]] for s in steps])
    np.testing.assert_allclose(got, ref, atol=1e-5)
    std = tiny[2].action_std
    d = res.to_dict(std)
    np.testing.assert_allclose(d["episodes"][0]["mae"], np.mean(np.abs(e.pred - e.target), 0))
    np.testing.assert_allclose(
        d["episodes"][0]["rmse_norm"], np.sqrt(np.mean(((e.pred - e.target) / std) ** 2, 0))
    )


def test_http_job_by_name_matches_offline_and_cli(server, data, tmp_path) -> None:
    _root, eps, tiny = data
    names = ["eps/ep_0000.h5", "eps/ep_0001.h5", "eps/broken.h5"]
    r = httpx.post(f"{server}/v1/score", json={"episodes": names, "stride": STRIDE})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["episodes"] == 3
    st = _wait_done(server, job["job_id"])
    assert st["status"] == "done", st
    assert st["progress"]["episodes_done"] == 3 and st["progress"]["fraction"] == 1.0
    result = httpx.get(f"{server}/v1/score/{job['job_id']}/result").json()
    assert [e["ok"] for e in result["episodes"]] == [True, True, False]
    assert result["episodes"][2]["name"].split("/")[-1] == "broken.h5"
    assert result["episodes"][2]["error"]
    assert result["summary"]["episodes_failed"] == 1
    assert result["dims"] == ["dx", "dy", "dz", "droll", "dpitch", "dyaw"]

    offline = score_episodes(BundlePolicy(tiny[3]), eps[:2], stride=STRIDE)
    for got, ref in zip(result["episodes"][:2], offline.episodes, strict=True):
        np.testing.assert_allclose(got["mae"], ref.mae, rtol=1e-6)
        np.testing.assert_allclose(got["rmse_norm"], ref.rmse_norm, rtol=1e-6)
    steps = [s for s in result["steps"] if s["episode"] == "eps/ep_0001.h5"]
    ref_err = _torch_step_errors(tiny, eps[1], [s["step"] for s in steps[:3]])
    np.testing.assert_allclose([s["err"] for s in steps[:3]], ref_err, atol=1e-5)

    csv_text = httpx.get(f"{server}/v1/score/{job['job_id']}/result", params={"format": "csv"}).text
    rows = list(csv.DictReader(io.StringIO(csv_text)))
    assert len(rows) == len(result["steps"])
    assert float(rows[0]["err_dx"]) == pytest.approx(result["steps"][0]["err"][0], rel=1e-9)
    ep_csv = httpx.get(
        f"{server}/v1/score/{job['job_id']}/result",
        params={"format": "csv", "table": "episodes"},
    ).text
    assert ep_csv.splitlines()[0].startswith("episode,ok,error,steps,mae_dx")

    # `ht score` (same code, command line) gives the same per-episode numbers
    out = tmp_path / "r.json"
    code = ht_main(
        ["score", *map(str, eps[:2]), "--bundle", str(tiny[3]), "--stride", str(STRIDE),
         "--json", str(out), "--csv", str(tmp_path / "s.csv"), "--quiet"]
    )  # fmt: skip
    assert code == 0
    cli = json.loads(out.read_text())
    np.testing.assert_allclose(
        [e["mae"] for e in cli["episodes"]], [e["mae"] for e in result["episodes"][:2]], rtol=1e-6
    )
    assert (tmp_path / "s.csv").read_text().count("\n") == len(cli["steps"]) + 1


def test_http_job_by_upload(server, data) -> None:
    _, eps, _ = data
    files = [("episodes", (p.name, p.read_bytes(), "application/x-hdf5")) for p in eps[:2]]
    r = httpx.post(f"{server}/v1/score", files=files, data={"stride": "8"})
    assert r.status_code == 202, r.text
    st = _wait_done(server, r.json()["job_id"])
    assert st["status"] == "done" and st["summary"]["episodes"] == 2
    assert st["summary"]["steps"] == 2 * len(range(0, 40, 8))


def test_paths_cannot_escape_the_data_root(server, data) -> None:
    root, eps, _ = data
    outside = root.parent / "outside.h5"
    outside.write_bytes(eps[0].read_bytes())
    (root / "link.h5").symlink_to(outside)
    for name in ["../outside.h5", str(outside), "eps/../../outside.h5", "link.h5", ""]:
        r = httpx.post(f"{server}/v1/score", json={"episodes": [name]})
        assert r.status_code == 400, (name, r.text)
        assert r.json()["error"]["code"] == "bad_path"
    r = httpx.post(f"{server}/v1/score", json={"episodes": ["eps/missing.h5"]})
    assert r.status_code == 404
    r = httpx.get(f"{server}/v1/score/nope")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = httpx.post(f"{server}/v1/score", content=b"x", headers={"content-type": "text/csv"})
    assert r.status_code == 415


def test_no_data_root_means_uploads_only(data) -> None:
    _, _, tiny = data
    app = create_app(Settings(bundle=tiny[3]))
    with serve_in_thread(app) as url:
        wait_ready(url)
        r = httpx.post(f"{url}/v1/score", json={"episodes": ["eps/ep_0000.h5"]})
        assert r.status_code == 400 and r.json()["error"]["code"] == "no_data_root"


def test_forged_episodes_fail_alone_without_reading_what_they_declare(data, tmp_path):
    """An episode declaring 2**28 audio rows it does not store, a NaN time, a 50000 x 1
    PNG frame, a string dataset: each is ``ok: false`` with a message naming the dataset or the
    limit (never the server's path, never an object repr), and costs no memory."""
    import resource

    from hostile_tools import forge_episode

    _, eps, tiny = data
    policy = BundlePolicy(tiny[3])
    kinds = ("sparse_audio", "nan_times", "bomb_frame", "object_dtype")
    paths = [forge_episode(eps[0], tmp_path / f"{k}.h5", k) for k in kinds]
    peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = score_episodes(policy, [*paths, eps[0]], stride=8)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak0) / 1024
    by_name = {e.name: e for e in res.episodes}
    assert by_name[eps[0].name].ok
    expected = {
        "sparse_audio.h5": "stores 0 bytes of it",
        "nan_times.h5": "non-finite time (nan) at row 3",
        "bomb_frame.h5": "frame 0: 50000x1",
        "object_dtype.h5": "steps/time_s has dtype",
    }
    for name, text in expected.items():
        e = by_name[name]
        assert not e.ok and text in e.error, (name, e.error)
        assert str(tmp_path) not in e.error and " at 0x" not in e.error
    assert grown_mb < 300, grown_mb
