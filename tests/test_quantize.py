"""Reduced-precision bundles (ht_service.quantize): int8 and fp16 copies of a float bundle, the
manifest's precision record, the accuracy report against the float bundle, and the commands.

Real ONNX Runtime quantisation on the committed default bundle (the tiny model) with synthetic
episodes; one test runs `ht export --quantize` on a freshly trained tiny run.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from ht_service.bundle import (  # noqa: E402
    DEFAULT_BUNDLE_DIR,
    BundleError,
    load_manifest,
    sha256_file,
    validate_manifest,
    verify_bundle,
)
from ht_service.cli import main as ht_main  # noqa: E402
from ht_service.quantize import (  # noqa: E402
    ACCURACY_NAME,
    QuantizeError,
    episode_observations,
    quantize_bundle,
)
from ht_service.runtime import BundlePolicy  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 4, seed=5, n_steps=40)


@pytest.fixture(scope="module")
def int8(tmp_path_factory: pytest.TempPathFactory, episodes: list[Path]) -> Path:
    out = tmp_path_factory.mktemp("q") / "int8"
    return quantize_bundle(
        DEFAULT_BUNDLE_DIR, out, mode="int8", calibration_episodes=episodes,
        n_calibration=16, n_eval=12,
    )  # fmt: skip


def _op_types(path: Path) -> set[str]:
    return {n.op_type for n in onnx.load(str(path)).graph.node}


def test_int8_bundle_records_its_precision_and_calibration(int8: Path, episodes) -> None:
    assert verify_bundle(int8).ok
    m = load_manifest(int8)
    p = m["precision"]
    assert p["mode"] == "int8"
    assert {r: g["scheme"] for r, g in p["graphs"].items()} == {
        "vision": "static", "audio": "static", "fusion": "static",
    }  # fmt: skip
    # three calibration episodes, the fourth held out for the report (never both)
    assert [e["name"] for e in p["calibration"]["episodes"]] == [e.name for e in episodes[:3]]
    assert p["calibration"]["episodes"][0]["sha256"] == sha256_file(episodes[0])
    assert [e["name"] for e in p["eval_episodes"]] == [episodes[3].name]
    assert p["calibration"]["observations"] == 16
    assert p["source_bundle_id"] == BundlePolicy(DEFAULT_BUNDLE_DIR).bundle_id
    # the graphs really are quantised: QDQ pairs in all three
    for graph in ("vision", "audio", "fusion"):
        assert {"QuantizeLinear", "DequantizeLinear"} <= _op_types(int8 / f"{graph}.onnx")
    assert p["graphs"]["fusion"]["calibration_inputs"] == 16  # the float encoders' embeddings
    assert (int8 / "vision.onnx").stat().st_size < 0.6 * (
        DEFAULT_BUNDLE_DIR / "vision.onnx"
    ).stat().st_size
    # the report is one of the bundle's hashed files
    assert m["files"][ACCURACY_NAME]["sha256"] == sha256_file(int8 / ACCURACY_NAME)
    policy = BundlePolicy(int8)
    assert policy.precision == "int8"
    assert BundlePolicy(DEFAULT_BUNDLE_DIR).precision == "float32"  # no precision key: float


def test_accuracy_report_matches_an_independent_comparison(int8: Path, episodes) -> None:
    report = json.loads((int8 / ACCURACY_NAME).read_text())
    f32, q8 = BundlePolicy(DEFAULT_BUNDLE_DIR), BundlePolicy(int8)
    # the same observations the report used (held-out episode, seed + 1)
    obs = episode_observations(f32, [episodes[3]], 12, seed=1)
    assert report["observations"] == len(obs) == 12

    def chunks(policy: BundlePolicy) -> np.ndarray:  # one call per frame and chunk, as served
        out = []
        for i in range(len(obs)):
            fe = np.concatenate([policy.embed_frames(im[None]) for im in obs.images[i]])
            out.append(policy.head(fe[None], policy.embed_audio(obs.spec[i : i + 1]))[0])
        return np.stack(out).astype(np.float64)

    a32, a8 = chunks(f32), chunks(q8)
    d = np.abs(a8 - a32).reshape(-1, 6)
    std = f32.action_std.astype(np.float64)
    np.testing.assert_allclose(report["all_rows"]["max_abs"], d.max(axis=0), rtol=1e-4)
    np.testing.assert_allclose(report["all_rows"]["mae_norm"], (d / std).mean(axis=0), rtol=1e-4)
    np.testing.assert_allclose(
        report["first_row"]["max_abs"], np.abs(a8 - a32)[:, 0].max(axis=0), rtol=1e-4
    )
    demo = np.abs(a32[:, 0] - obs.actions) / std
    np.testing.assert_allclose(
        report["vs_demonstrations_first_row"]["float32"]["mae_norm"], demo.mean(axis=0), rtol=1e-4
    )
    # int8 changes the actions a little, not a lot (the tiny model: a few % of the action std)
    assert 0 < report["summary"]["max_mae_norm"] < 0.2
    assert report["units"] == ["m", "m", "m", "rad", "rad", "rad"]


def test_fp16_bundle_via_the_command(tmp_path: Path, episodes, capsys) -> None:
    out = tmp_path / "fp16"
    rc = ht_main([
        "bundle", "quantize", str(DEFAULT_BUNDLE_DIR), "--out", str(out), "--mode", "fp16",
        "--eval-episodes", str(episodes[3]), "--n-eval", "8",
    ])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "fp16 vs float32 on 8 held-out observations" in text and "dpitch" in text
    m = load_manifest(out)
    assert m["precision"]["mode"] == "fp16" and m["precision"]["calibration"] is None
    model = onnx.load(str(out / "vision.onnx"))
    f16 = onnx.TensorProto.FLOAT16
    assert any(t.data_type == f16 for t in model.graph.initializer)
    # inputs and outputs stay float32: clients send and receive the same arrays
    assert model.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert verify_bundle(out).ok
    report = json.loads((out / ACCURACY_NAME).read_text())
    assert 0 < report["summary"]["max_abs_norm"] < 0.05  # fp16 is far closer than int8


def test_refusals_name_the_problem(tmp_path: Path, int8: Path, episodes) -> None:
    with pytest.raises(QuantizeError, match="already int8"):
        quantize_bundle(int8, tmp_path / "again", calibration_episodes=episodes)
    with pytest.raises(QuantizeError, match="held-out episodes"):
        quantize_bundle(DEFAULT_BUNDLE_DIR, tmp_path / "a", calibration_episodes=episodes[:1])
    with pytest.raises(QuantizeError, match="in both"):
        quantize_bundle(
            DEFAULT_BUNDLE_DIR, tmp_path / "b", calibration_episodes=episodes[:2],
            eval_episodes=episodes[1:2],
        )  # fmt: skip
    with pytest.raises(QuantizeError, match="exists"):
        quantize_bundle(DEFAULT_BUNDLE_DIR, int8, calibration_episodes=episodes)
    with pytest.raises(QuantizeError, match="mode must be"):
        quantize_bundle(DEFAULT_BUNDLE_DIR, tmp_path / "c", mode="int4")
    with pytest.raises(QuantizeError, match=r"schemes\['vision'\]"):
        quantize_bundle(
            DEFAULT_BUNDLE_DIR, tmp_path / "d", calibration_episodes=episodes,
            schemes={"vision": "int4"},
        )  # fmt: skip
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # nothing half-written
    # a manifest whose precision is not one this server knows is refused
    m = load_manifest(DEFAULT_BUNDLE_DIR)
    with pytest.raises(BundleError, match="precision"):
        validate_manifest(dict(m, precision={"mode": "int4"}))
    assert rc_of_cli_with_bad_schemes(tmp_path, episodes) == 1


def rc_of_cli_with_bad_schemes(tmp_path: Path, episodes) -> int:
    return ht_main([
        "bundle", "quantize", str(DEFAULT_BUNDLE_DIR), "--out", str(tmp_path / "e"),
        "--calibration-episodes", *map(str, episodes), "--schemes", "vision",
    ])  # fmt: skip


def test_schemes_per_graph_and_a_float_copy(tmp_path: Path, episodes) -> None:
    out = quantize_bundle(
        DEFAULT_BUNDLE_DIR, tmp_path / "mixed", calibration_episodes=episodes, n_calibration=8,
        n_eval=4, schemes={"vision": "dynamic", "audio": "float", "fusion": "dynamic"},
    )  # fmt: skip
    assert sha256_file(out / "audio.onnx") == sha256_file(DEFAULT_BUNDLE_DIR / "audio.onnx")
    assert "ConvInteger" in _op_types(out / "vision.onnx")  # dynamic Conv
    assert "MatMulInteger" in _op_types(out / "fusion.onnx")  # dynamic head
    graphs = load_manifest(out)["precision"]["graphs"]
    assert graphs["fusion"] == {
        "scheme": "dynamic", "weights": "int8", "activations": "dynamic uint8",
    }  # fmt: skip
    assert graphs["audio"] == {"scheme": "float"}


def test_ht_export_quantize_on_a_run(tmp_path: Path, episodes) -> None:
    pytest.importorskip("torch")
    from ht_service.policy import ModelConfig, TrainConfig
    from ht_service.policy.train import train

    data = tmp_path / "eps"
    data.mkdir()
    for p in episodes:
        shutil.copy(p, data / p.name)
    run = tmp_path / "run"
    train(
        data, run, ModelConfig.tiny(), TrainConfig.tiny(epochs=1, batch_size=32, num_threads=2),
        progress=False, device="cpu",
    )  # fmt: skip
    out = tmp_path / "bundle"
    argv = ["export", str(run), "--out", str(out), "--quantize", "int8"]
    assert ht_main([*argv, "--n-calibration", "8", "--n-eval", "4"]) == 0
    assert BundlePolicy(out).precision == "float32"  # the float bundle is still written
    q = BundlePolicy(tmp_path / "bundle-int8")
    assert q.precision == "int8"
    split = json.loads((run / "config.json").read_text())["split"]
    p = q.manifest["precision"]
    assert [e["name"] for e in p["calibration"]["episodes"]] == split["train"]
    assert [e["name"] for e in p["eval_episodes"]] == split["val"]


def test_closed_loop_comparison_runs_both_bundles_on_the_same_seeds(tmp_path, int8) -> None:
    """`ht evidence precision`'s stage, tiny: 2 short rollouts per bundle through real servers."""
    pytest.importorskip("mujoco")
    from ht_service.evidence.pipeline import read_jsonl
    from ht_service.evidence.precision import PRECISION_JSONL, compare_precision

    out = tmp_path / "prec"
    s = compare_precision(
        DEFAULT_BUNDLE_DIR, int8, out, task="spatula", rollouts=2, duration_s=0.6,
        render=(48, 64),
    )  # fmt: skip
    rows = read_jsonl(out / PRECISION_JSONL)
    assert sorted((r["label"], r["rollout_seed"]) for r in rows) == [
        ("float32", 10_000), ("float32", 10_001), ("int8", 10_000), ("int8", 10_001),
    ]  # fmt: skip
    for label in ("float32", "int8"):
        mine = [r for r in rows if r["label"] == label]
        assert s["rates"][label]["rollouts"] == 2
        assert s["rates"][label]["successes"] == sum(r["success"] for r in mine)
        assert all(r["steps"] and r["steps"] > 0 for r in mine)
    assert s["paired"]["seeds"] == 2
    assert sum(v for k, v in s["paired"].items() if k != "seeds") == 2
    assert json.loads((out / "precision.json").read_text())["rates"] == s["rates"]
    # resumable: a second call finds every rollout done and runs none
    compare_precision(
        DEFAULT_BUNDLE_DIR, int8, out, task="spatula", rollouts=2, duration_s=0.6,
        render=(48, 64),
    )  # fmt: skip
    assert len(read_jsonl(out / PRECISION_JSONL)) == 4
    with pytest.raises(ValueError, match="float32"):
        compare_precision(int8, int8, out, rollouts=1)


def test_static_head_answers_a_row_alike_alone_or_batched(int8: Path, tmp_path, episodes) -> None:
    """Why the head is static by default: the server batches chunks of different sessions."""
    dyn = quantize_bundle(
        DEFAULT_BUNDLE_DIR, tmp_path / "dyn", calibration_episodes=episodes, n_calibration=8,
        n_eval=4, schemes={"fusion": "dynamic"},
    )  # fmt: skip
    rng = np.random.default_rng(3)
    ref = BundlePolicy(DEFAULT_BUNDLE_DIR)
    fe = rng.normal(0, 1, (2, 4, ref.vision_dim)).astype(np.float32)
    fe[1] *= 8  # a second session whose embeddings span a wider range
    ae = rng.normal(0, 1, (2, ref.audio_dim)).astype(np.float32)
    spread = {}
    for name, path in (("static", int8), ("dynamic", dyn)):
        p = BundlePolicy(path)
        alone = p.head_normalized(fe[:1], ae[:1])[0]
        batched = p.head_normalized(fe, ae)[0]
        spread[name] = float(np.max(np.abs(alone - batched)))
    assert spread["static"] < 1e-5
    assert spread["dynamic"] > 100 * max(spread["static"], 1e-7)
