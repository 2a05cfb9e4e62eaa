"""Policy network, configs and the pretrained-checkpoint loaders (published file layouts)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
torchvision = pytest.importorskip("torchvision")

from ht_service.policy.checkpoints import (  # noqa: E402
    CheckpointError,
    apply_state,
    convert_weights,
    load_checkpoint_file,
    load_encoders_file,
    load_pretrained,
    load_pretrained_with_provenance,
)
from ht_service.policy.config import VARIANTS, ModelConfig, TrainConfig  # noqa: E402
from ht_service.policy.encoders import (  # noqa: E402
    AVIDAudioEncoder,
    ByolaNTT2020,
    R3MVisionEncoder,
    _NarrowResNet18,
)
from ht_service.policy.model import FusionHead, PolicyNet, count_parameters  # noqa: E402

torch.set_num_threads(1)


def _randomize(sd: dict) -> dict:
    """Distinct random values per tensor, so a tensor landing in the wrong place is caught."""
    g = torch.Generator().manual_seed(0)
    out = {}
    for k, v in sd.items():
        if v.dtype.is_floating_point:
            out[k] = torch.randn(v.shape, generator=g)
        else:
            out[k] = torch.full_like(v, 7)
    return out


# -- configs and network ---------------------------------------------------------------------


def test_config_round_trip_and_validation() -> None:
    for cfg in (ModelConfig.paper(), ModelConfig.tiny("mlp_fusion"), ModelConfig.paper("byola")):
        assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    t = TrainConfig.tiny(epochs=3)
    assert TrainConfig.from_dict(json.loads(json.dumps(t.to_dict()))) == t
    p = ModelConfig.paper()
    assert (p.horizon, p.default_h, p.frame_offsets, p.embed_dim, p.n_heads) == (
        8, 2, (-45, -30, -15, 0), 512, 8,
    )  # fmt: skip
    tp = TrainConfig.paper()
    assert (tp.batch_size, tp.epochs, tp.patience, tp.lr, tp.aug_p) == (64, 100, 15, 1e-3, 0.5)
    assert tp.color_jitter == (0.3, 0.3, 0.1, 0.2)
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="nope")
    with pytest.raises(ValueError, match="default_h"):
        ModelConfig(horizon=2, default_h=3)
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.from_dict({"bogus": 1})


def test_paper_parameter_counts() -> None:
    c = count_parameters(PolicyNet(ModelConfig.paper()))
    assert c["vision_encoder"] == 11_176_512  # torchvision resnet18 without fc
    assert c["audio_encoder"] == 4_725_696  # AVID Conv2D depth 10
    assert 18e6 < c["total"] < 21e6  # "about 20 M"
    mlp = count_parameters(PolicyNet(ModelConfig.paper("mlp_fusion")))
    assert abs(mlp["fusion_head"] - c["fusion_head"]) / c["fusion_head"] < 0.01
    vo = PolicyNet(ModelConfig.paper("vision_only"))
    assert vo.audio_encoder is None and vo.fusion_head.pos_emb.shape == (4, 512)
    byola = PolicyNet(ModelConfig.paper("byola"))
    assert 5.2e6 < count_parameters(byola)["audio_encoder"] - 2048 * 512 - 512 < 5.4e6


@pytest.mark.parametrize("variant", VARIANTS)
def test_tiny_variants_forward_and_separable_parts(variant: str) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig.tiny(variant)
    net = PolicyNet(cfg).eval()
    fe = pytest.importorskip("ht_service.frontend")
    t, f = fe.FrontendConfig.preset(cfg.audio_preset).shape[1:]
    images = torch.rand(2, 4, 3, 64, 64) * 255
    spec = torch.randn(2, 1, t, f) if cfg.has_audio else None
    with torch.no_grad():
        y = net(images, spec)
        frame_emb = net.vision_encoder(images.flatten(0, 1)).view(2, 4, -1)
        audio_emb = None if net.audio_encoder is None else net.audio_encoder(spec)
        y2 = net.fusion_head(frame_emb, audio_emb)
    assert y.shape == (2, 8, 6)
    torch.testing.assert_close(y, y2)
    assert net.fusion_head.tokens(frame_emb, audio_emb).shape == (2, cfg.n_tokens, 64)
    assert count_parameters(net)["total"] < 700_000  # the tiny bundle stays well under 3 MB
    if variant == "frozen_audio":
        net.train()
        assert not any(p.requires_grad for p in net.audio_encoder.parameters())
        assert not net.audio_encoder.training and net.vision_encoder.training


def test_r3m_input_convention_and_narrow_resnet_layout() -> None:
    enc = R3MVisionEncoder(64).eval()
    x = torch.rand(2, 3, 64, 64) * 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        ref = enc.convnet((x / 255 - mean) / std)
        torch.testing.assert_close(enc(x), ref, rtol=1e-4, atol=1e-4)
    # the narrow network at width 64 is exactly torchvision's resnet18 (names, shapes, outputs)
    tv = torchvision.models.resnet18(weights=None).eval()
    tv.fc = torch.nn.Identity()
    mine = _NarrowResNet18(64).eval()
    tv_sd = tv.state_dict()
    assert {k: v.shape for k, v in mine.state_dict().items()} == {
        k: v.shape for k, v in tv_sd.items()
    }
    mine.load_state_dict(tv_sd)
    with torch.no_grad():
        torch.testing.assert_close(mine(x), tv(x))


def test_mlp_fusion_hidden_matches_transformer_size() -> None:
    cfg = ModelConfig.paper("mlp_fusion")
    assert FusionHead.matched_mlp_hidden(cfg) > cfg.head_hidden


# -- checkpoint loaders ----------------------------------------------------------------------


def _avid_checkpoint(path: Path) -> dict:
    audio = _randomize(AVIDAudioEncoder(64).state_dict())
    model = {f"module.audio_model.{k}": v for k, v in audio.items()}
    model["module.video_model.conv1.0.weight"] = torch.zeros(64, 3, 3, 7, 7)
    model["module.audio_proj.projection.0.weight"] = torch.zeros(512, 512)
    torch.save(
        {
            "epoch": 40,
            "model": model,
            "optimizer": {"state": {}, "param_groups": [{"lr": 5e-4, "params": [0, 1]}]},
            "train_criterion": {"memory_audio": torch.zeros(16, 128)},
        },
        path,
    )
    return audio


def _r3m_checkpoint(path: Path) -> dict:
    tv = torchvision.models.resnet18(weights=None)
    tv.fc = torch.nn.Identity()
    vision = _randomize(tv.state_dict())
    sd = {f"module.convnet.{k}": v for k, v in vision.items()}
    sd["module.lang_enc.model.embeddings.weight"] = torch.zeros(4, 4)
    sd["module.lang_rew.0.weight"] = torch.zeros(4, 4)
    torch.save({"r3m": sd}, path)
    return vision


def test_avid_and_r3m_checkpoints_land_in_the_policy(tmp_path: Path) -> None:
    audio = _avid_checkpoint(tmp_path / "checkpoint.pth.tar")
    vision = _r3m_checkpoint(tmp_path / "model.pt")
    info = convert_weights(
        tmp_path / "encoders.safetensors",
        avid=tmp_path / "checkpoint.pth.tar",
        r3m=tmp_path / "model.pt",
    )
    assert info["tensors"] == len(audio) + len(vision)
    assert len(info["audio_avid_sha256"]) == 64
    parts = load_encoders_file(tmp_path / "encoders.safetensors")
    assert set(parts) == {"audio_avid", "vision_r3m"}
    assert not any("lang" in k for k in parts["vision_r3m"])
    net = PolicyNet(ModelConfig.paper("avid"))
    loaded, weights = load_pretrained_with_provenance(net, tmp_path / "encoders.safetensors")
    assert set(loaded) == {"vision", "audio"}
    assert weights["audio"]["origin"] == "avid_audioset"
    assert weights["audio"]["frontend_trained_on"] == "avid24k"
    assert weights["audio"]["sha256"] == info["audio_avid_sha256"]
    assert weights["vision"]["origin"] == "r3m" and weights["vision"]["source"] == "model.pt"
    for k, v in audio.items():
        torch.testing.assert_close(net.audio_encoder.state_dict()[k], v, rtol=0, atol=0)
    for k, v in vision.items():
        torch.testing.assert_close(net.vision_encoder.convnet.state_dict()[k], v, rtol=0, atol=0)
    # the scratch variant keeps its random audio encoder but gets R3M vision
    scratch = PolicyNet(ModelConfig.paper("scratch"))
    before = scratch.audio_encoder.conv1[0].weight.clone()
    assert set(load_pretrained(scratch, tmp_path / "encoders.safetensors", audio=False)) == {
        "vision"
    }
    torch.testing.assert_close(scratch.audio_encoder.conv1[0].weight, before)


def test_byola_state_dicts(tmp_path: Path) -> None:
    sd = _randomize(ByolaNTT2020(d=2048).state_dict())
    torch.save(sd, tmp_path / "AudioNTT2020-BYOLA-64x96d2048.pth")
    wrapped = {"state_dict": {f"model.encoder.{k}": v for k, v in sd.items()}}
    torch.save(wrapped, tmp_path / "wrapped.pth")
    for name in ("AudioNTT2020-BYOLA-64x96d2048.pth", "wrapped.pth"):
        net = PolicyNet(ModelConfig.paper("byola"))
        assert load_pretrained(net, byola=tmp_path / name) == {"audio": f"BYOL-A from {name}"}
        for k, v in sd.items():
            torch.testing.assert_close(net.audio_encoder.net.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="variant"):
        load_pretrained(PolicyNet(ModelConfig.tiny("avid")), byola=tmp_path / "wrapped.pth")


def test_loader_errors_name_the_keys(tmp_path: Path) -> None:
    audio = AVIDAudioEncoder(64).state_dict()
    bad = {f"module.audio_model.{k}": v for k, v in audio.items() if k != "block2.conv1.weight"}
    bad["module.audio_model.block9.conv1.weight"] = torch.zeros(1)
    bad["module.audio_model.block1.bn1.weight"] = torch.zeros(3)
    torch.save({"model": bad}, tmp_path / "bad.pth.tar")
    with pytest.raises(CheckpointError) as err:
        convert_weights(tmp_path / "x.safetensors", avid=tmp_path / "bad.pth.tar")
    msg = str(err.value)
    assert "missing keys: block2.conv1.weight" in msg
    assert "unexpected keys: block9.conv1.weight" in msg
    assert "block1.bn1.weight (checkpoint (3,), model (64,))" in msg
    # a file of the wrong kind says what it expected
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="'r3m'"):
        convert_weights(tmp_path / "x.safetensors", r3m=tmp_path / "other.pt")
    # narrow networks do not accept paper-size weights
    with pytest.raises(CheckpointError, match="mis-shaped"):
        apply_state(AVIDAudioEncoder(8), dict(audio), "paper AVID")
    # pickled objects are never loaded
    torch.save({"model": argparse.Namespace(a=1)}, tmp_path / "pickled.pt")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint_file(tmp_path / "pickled.pt")


def test_cli_params_and_convert(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ht_service.cli import main

    assert main(["policy", "params", "--config", "tiny", "--variant", "all", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["parameters"]) == set(VARIANTS)
    _r3m_checkpoint(tmp_path / "model.pt")
    assert main(["policy", "convert-weights", "--r3m", str(tmp_path / "model.pt"),
                 "--out", str(tmp_path / "enc.safetensors")]) == 0  # fmt: skip
    assert (tmp_path / "enc.safetensors").exists()
    assert main(["policy", "convert-weights", "--out", str(tmp_path / "y.safetensors")]) == 2
