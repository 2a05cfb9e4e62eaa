"""`ht score --ray` against a local Ray instance: Ray Data over the episode files, ONNX Runtime
sessions in an actor pool; the result must equal the local scorer's on the same files, value
for value, bad files included (docs/serving.md, *Scale-out*)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")

from ht_service.bundle import DEFAULT_BUNDLE_DIR  # noqa: E402
from ht_service.cli import main as ht_main  # noqa: E402
from ht_service.runtime import BundlePolicy  # noqa: E402
from ht_service.scoring import score_episodes  # noqa: E402
from ht_service.scoring_ray import score_episodes_ray  # noqa: E402

STRIDE = 3


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> list[Path]:
    from ht_service.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("eps")
    eps = write_synthetic_dataset(root, 3, seed=31, n_steps=45, mic_latency_s=0.01)
    broken = root / "broken.h5"
    broken.write_bytes(b"not an hdf5 file")
    return [eps[0], broken, eps[1], root / "missing.h5", eps[2]]


@pytest.fixture(scope="module")
def local_ray():
    t0 = time.monotonic()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    print(f"ray.init: {time.monotonic() - t0:.1f} s")
    yield
    ray.shutdown()


def _without_seconds(d: dict) -> dict:
    d = dict(d)
    d["summary"] = {k: v for k, v in d["summary"].items() if k != "seconds"}
    return d


def test_ray_scores_equal_the_local_scorer(episodes, local_ray) -> None:
    policy = BundlePolicy(DEFAULT_BUNDLE_DIR, threads=1)
    std = np.asarray(policy.action_std, dtype=np.float64)
    local = score_episodes(policy, episodes, stride=STRIDE)
    seen: list[tuple[int, int]] = []
    t0 = time.monotonic()
    remote = score_episodes_ray(
        DEFAULT_BUNDLE_DIR,
        episodes,
        stride=STRIDE,
        actors=2,
        threads=1,
        progress=lambda done, steps: seen.append((done, steps)),
    )
    print(f"ray scoring of {len(episodes)} files: {time.monotonic() - t0:.1f} s")
    a, b = local.to_dict(std), remote.to_dict(std)
    assert _without_seconds(a) == _without_seconds(b)  # exact: same code, same sessions
    assert local.steps_csv(std) == remote.steps_csv(std)
    assert local.episodes_csv() == remote.episodes_csv()
    # the values are real scores, not empty tables: 3 good episodes of 15 scored steps each
    assert [e["ok"] for e in b["episodes"]] == [True, False, True, False, True]
    assert b["summary"]["steps"] == 45 and len(b["steps"]) == 45
    assert 0 < b["summary"]["mse_norm"] < 100
    assert "broken.h5" in b["episodes"][1]["error"] and "missing.h5" in b["episodes"][3]["error"]
    assert str(episodes[1].parent) not in json.dumps(b)  # names, never the paths
    assert [d for d, _ in seen] == [1, 2, 3, 4, 5] and seen[-1][1] == 45


def test_ht_score_ray_cli_writes_the_same_files(episodes, local_ray, tmp_path) -> None:
    good = [str(episodes[0]), str(episodes[2])]
    out = {}
    for mode in ("local", "ray"):
        args = ["score", *good, "--stride", str(STRIDE), "--threads", "1", "--quiet"]
        args += ["--json", str(tmp_path / f"{mode}.json"), "--csv", str(tmp_path / f"{mode}.csv")]
        if mode == "ray":
            args += ["--ray", "--actors", "1"]
        assert ht_main(args) == 0
        out[mode] = (
            _without_seconds(json.loads((tmp_path / f"{mode}.json").read_text())),
            (tmp_path / f"{mode}.csv").read_text(),
        )
    assert out["local"] == out["ray"]
    assert out["ray"][0]["summary"]["episodes"] == 2 and out["ray"][1].count("\n") == 31


def test_ray_arguments_are_checked(episodes, local_ray) -> None:
    with pytest.raises(ValueError, match="actors must be >= 1"):
        score_episodes_ray(DEFAULT_BUNDLE_DIR, episodes, actors=0)
    with pytest.raises(ValueError, match="already initialised"):
        score_episodes_ray(DEFAULT_BUNDLE_DIR, episodes, address="auto")
    assert ht_main(["score", str(episodes[0]), "--actors", "2"]) == 2


def test_serving_and_client_paths_never_import_ray() -> None:
    code = (
        "import sys, ht_service.server.app, ht_service.scoring, client.stream, "
        "ht_service.scale.haproxy, ht_service.cli; "
        "ht_service.cli.build_parser(); assert 'ray' not in sys.modules, 'ray imported'"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
