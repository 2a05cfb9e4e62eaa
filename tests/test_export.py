"""ht export: torch -> three ONNX graphs + manifest, refused unless ORT reproduces torch.

Also covers `ht bundle verify` (hashes, schema, graph shapes) on the exported bundles.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from server_helpers import make_tiny_bundle  # noqa: E402

from ht_service import bundle as bundle_mod  # noqa: E402
from ht_service import export as export_mod  # noqa: E402
from ht_service.cli import main as ht_main  # noqa: E402
from ht_service.policy import ModelConfig, Normalization, PolicyNet  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 2, seed=11)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory, episodes: list[Path]):
    return make_tiny_bundle(tmp_path_factory.mktemp("b") / "bundle", episodes, seed=2)


def test_bundle_layout_and_manifest(tiny) -> None:
    _net, cfg, norm, path = tiny
    names = sorted(p.name for p in path.iterdir())
    assert names == ["audio.onnx", "fusion.onnx", "manifest.json", "vision.onnx"]
    m = json.loads((path / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["format"] == "hearing-touch-bundle"
    assert m["variant"] == "scratch" and m["model_config"] == cfg.to_dict()
    assert m["weights"]["audio"]["origin"] == m["weights"]["vision"]["origin"] == "random"
    assert m["frame_offsets"] == [-45, -30, -15, 0] and m["horizon"] == 8 and m["default_h"] == 2
    assert m["control_rate_hz"] == 30.0 and m["camera_rate_hz"] == 30.0
    assert m["image"]["crop"] == cfg.image.crop and m["image"]["value_range"] == "0..255"
    np.testing.assert_allclose(m["action_normalization"]["std"], norm.action_std)
    np.testing.assert_allclose(m["frontend"]["norm_mean"], norm.audio_mean, rtol=1e-6)
    assert m["frontend"]["name"] == "paper16k"
    assert m["vision_dim"] == cfg.vision_dim and m["audio_dim"] == cfg.audio_dim
    for name, entry in m["files"].items():
        assert entry["sha256"] == bundle_mod.sha256_file(path / name)
    check = m["export"]["check"]
    assert check["ok"] and check["tol"] == 1e-4
    assert {c["inputs"] for c in check["cases"]} == {"real", "random", "random_batch1"}
    assert check["max_abs_actions_norm"] < 1e-4
    assert m["graphs"]["audio"]["inputs"][0]["shape"][2:] == [200, 128]
    assert m["training"]["test_bundle"] is True


def test_graphs_have_dynamic_batch_and_match_torch(tiny) -> None:
    import onnxruntime as ort

    net, cfg, _norm, path = tiny
    sess = ort.InferenceSession(str(path / "vision.onnx"), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).uniform(0, 255, (5, 3, 64, 64)).astype(np.float32)
    got = sess.run(None, {"images": x})[0]
    with torch.no_grad():
        ref = net.vision_encoder(torch.from_numpy(x)).numpy()
    assert got.shape == (5, cfg.vision_dim)
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_export_refuses_a_mismatching_graph_and_writes_nothing(tmp_path, episodes, monkeypatch):
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    net = PolicyNet(cfg).eval()
    norm = Normalization(action_mean=np.zeros(6), action_std=np.ones(6))
    real_export = export_mod._export_module

    def sabotaged(module, args, path, inputs, outputs):
        if path.name == "fusion.onnx":  # export a head with different weights
            module = PolicyNet(cfg).eval().fusion_head
        return real_export(module, args, path, inputs, outputs)

    monkeypatch.setattr(export_mod, "_export_module", sabotaged)
    out = tmp_path / "bundle"
    with pytest.raises(export_mod.ExportError, match="does not reproduce torch"):
        export_mod.export_bundle(net, cfg, norm, out, check_episodes=episodes[:1])
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left behind


def test_export_refuses_to_overwrite_without_force(tiny) -> None:
    net, cfg, norm, path = tiny
    with pytest.raises(export_mod.ExportError, match="exists"):
        export_mod.export_bundle(net, cfg, norm, path)


def test_vision_only_bundle(tmp_path, episodes) -> None:
    from ht_service.runtime import BundlePolicy

    net, _cfg, norm, path = make_tiny_bundle(tmp_path / "vo", episodes[:1], variant="vision_only")
    assert not (path / "audio.onnx").exists()
    m = json.loads((path / "manifest.json").read_text())
    assert m["audio_dim"] is None and "audio" not in m["graphs"]
    assert [i["name"] for i in m["graphs"]["fusion"]["inputs"]] == ["frame_emb"]
    assert bundle_mod.verify_bundle(path).ok
    policy = BundlePolicy(path)
    frames = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(4)]
    actions = policy.act(frames, None, None)
    imgs = policy.preprocess_frames(frames)[None]
    with torch.no_grad():
        ref = net(torch.from_numpy(imgs)).numpy()[0] * norm.action_std + norm.action_mean
    np.testing.assert_allclose(actions, ref, atol=1e-5)


def test_verify_finds_tampering(tiny, tmp_path, capsys) -> None:
    path = tiny[3]
    assert bundle_mod.verify_bundle(path).ok
    assert ht_main(["bundle", "verify", str(path)]) == 0

    bad = tmp_path / "tampered"
    shutil.copytree(path, bad)
    with open(bad / "fusion.onnx", "ab") as f:
        f.write(b"\0")
    report = bundle_mod.verify_bundle(bad)
    assert not report.ok and any("fusion.onnx" in p for p in report.problems)
    assert ht_main(["bundle", "verify", str(bad)]) == 1

    m = json.loads((path / "manifest.json").read_text())
    (bad / "fusion.onnx").write_bytes((path / "fusion.onnx").read_bytes())
    m2 = dict(m, horizon=9)  # graph output is (B, 8, 6): shape check must catch it
    (bad / "manifest.json").write_text(json.dumps(m2))
    report = bundle_mod.verify_bundle(bad)
    assert any("actions_norm" in p for p in report.problems), report.problems

    del m2["graphs"]
    (bad / "manifest.json").write_text(json.dumps(m2))
    report = bundle_mod.verify_bundle(bad)
    assert any("missing keys ['graphs']" in p for p in report.problems)

    m3 = json.loads(json.dumps(m))
    m3["files"]["../etc/passwd"] = m3["files"].pop("vision.onnx")
    (bad / "manifest.json").write_text(json.dumps(m3))
    assert any("plain file name" in p for p in bundle_mod.verify_bundle(bad).problems)

    assert not bundle_mod.verify_bundle(tmp_path / "nowhere").ok
    capsys.readouterr()


def test_ht_export_command_on_a_run_folder(tmp_path, episodes) -> None:
    """`ht export RUN` through P's run-folder loader (a run saved by P's trainer)."""
    from ht_service.policy import TrainConfig
    from ht_service.policy.train import train

    run = tmp_path / "run"
    folder = episodes[0].parent
    train(
        folder,
        run,
        ModelConfig.tiny(),
        TrainConfig.tiny(epochs=1, batch_size=32, num_threads=2),
        progress=False,
        device="cpu",
    )
    out = tmp_path / "bundle"
    # no --check-episodes: the run's own validation episodes are the real inputs
    assert ht_main(["export", str(run), "--out", str(out)]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["training"]["run"] == "run" and m["training"]["epochs_run"] >= 1
    assert {c["inputs"] for c in m["export"]["check"]["cases"]} >= {"real", "random"}
    assert bundle_mod.verify_bundle(out).ok
    # a run whose episodes are gone: refused unless the user accepts random inputs only
    cfg_path = run / "config.json"
    c = json.loads(cfg_path.read_text())
    cfg_path.write_text(json.dumps(dict(c, episodes=str(tmp_path / "gone"))))
    assert ht_main(["export", str(run), "--out", str(tmp_path / "b2")]) == 1
    assert not (tmp_path / "b2").exists()
    assert ht_main(["export", str(run), "--out", str(tmp_path / "b2"), "--random-only"]) == 0


@pytest.mark.parametrize("variant", ["byola", "mlp_fusion"])
def test_other_variants_export_and_serve_like_torch(tmp_path, episodes, variant) -> None:
    """The BYOL-A encoder (its own frontend preset) and the MLP fusion head export too."""
    from ht_service.episodes import EpisodeReader
    from ht_service.frontend import FrontendConfig, spectrogram
    from ht_service.runtime import BundlePolicy, select_frame_indices

    net, cfg, norm, path = make_tiny_bundle(tmp_path / variant, episodes[:1], variant=variant)
    m = json.loads((path / "manifest.json").read_text())
    assert m["variant"] == variant and m["frontend"]["name"] == cfg.audio_preset
    policy = BundlePolicy(path)
    r = EpisodeReader(episodes[0])
    t = float(r.frame_times_s[40])
    idx = select_frame_indices(r.frame_times_s, t, cfg.frame_offsets, 30.0)
    end = r.sample_at_time(t)
    frames = [r.frame(i) for i in idx]
    got = policy.act(frames, r.audio[:end], 32000)
    spec = spectrogram(r.audio[:end], 32000, FrontendConfig.from_dict(m["frontend"]))[None]
    with torch.no_grad():
        ref = net(torch.from_numpy(policy.preprocess_frames(frames)[None]), torch.from_numpy(spec))
    np.testing.assert_allclose(got, ref.numpy()[0] * norm.action_std + norm.action_mean, atol=1e-5)
