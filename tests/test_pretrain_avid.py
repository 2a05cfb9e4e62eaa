"""`ht pretrain avid`: the AVID objective's parts, a tiny run whose loss falls, resuming, and the
encoder it writes loading into the `avid` and `frozen_audio` variants with its provenance."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ht_service.policy.avid import (  # noqa: E402
    MemoryBank,
    nce_loss,
    pretrain_avid,
    retrieval_accuracy,
    sample_excluding,
)
from ht_service.policy.config import AvidConfig, ModelConfig, TrainConfig  # noqa: E402
from ht_service.synthetic import write_synthetic_dataset  # noqa: E402

torch.set_num_threads(1)

CFG = AvidConfig.tiny(epochs=6, clip_stride=2, batch_size=16, retrieval_n=16, num_threads=1)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("eps")
    write_synthetic_dataset(folder, 5, seed=3)
    return folder


@pytest.fixture(scope="module")
def run(episodes: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("avid")
    return out, pretrain_avid(episodes, out, CFG, progress=False)


def test_nce_loss_is_avids_formula() -> None:
    g = torch.Generator().manual_seed(0)
    pos, neg = torch.randn(4, 1, generator=g) * 3, torch.randn(4, 7, generator=g) * 3
    z, k = 0.8, 7
    pmt = pos.exp() / (pos.exp() + k * z)
    pon = k * z / (neg.exp() + k * z)
    ref = (-pmt.log().mean(-1) - pon.log().sum(-1)).mean()
    torch.testing.assert_close(nce_loss(pos, neg, math.log(z), k), ref)
    # large scores (T = 0.07) stay finite in the log domain
    assert torch.isfinite(nce_loss(pos * 100, neg * 100, 10.0, k))


def test_negatives_never_hit_the_excluded_clips() -> None:
    g = torch.Generator().manual_seed(1)
    excluded = torch.tensor([[0, 3, 4], [2, 5, 9]])
    idx = sample_excluding(excluded, 10, 2000, g)
    for row, ex in zip(idx, excluded, strict=True):
        got = set(row.tolist())
        assert not got & set(ex.tolist())
        assert got == set(range(10)) - set(ex.tolist())  # and every other clip can be drawn


def test_memory_bank_follows_with_momentum() -> None:
    bank = MemoryBank(5, 4, 0.5, torch.Generator().manual_seed(0))
    old = bank.video[2].clone()
    e = torch.nn.functional.normalize(torch.tensor([[1.0, 2.0, 0.0, 0.0]]), dim=1)
    bank.update(torch.tensor([2]), e, e)
    want = torch.nn.functional.normalize(0.5 * old + 0.5 * e[0], dim=0)
    torch.testing.assert_close(bank.video[2], want)
    assert torch.allclose(bank.video.norm(dim=1), torch.ones(5))


def test_same_episode_negatives_stay_in_the_episode_and_away_in_time() -> None:
    from ht_service.policy.avid import ClipSet, same_episode_negatives

    names = ["a"] * 6 + ["b"] * 6
    times = np.array([0, 1, 2, 3, 4, 5] * 2, dtype=float)
    clips = ClipSet(names, times, np.zeros((12, 1), int), np.zeros((12, 1, 2, 2), np.float32), {})
    y = torch.tensor([0, 8])
    idx = same_episode_negatives(y, clips, 500, 2.5, torch.Generator().manual_seed(0))
    ep = np.array(names)
    for row, anchor in zip(idx.numpy(), y.numpy(), strict=True):
        assert np.all(ep[row] == ep[anchor])
        assert set(row.tolist()) == {i for i in range(12) if ep[i] == ep[anchor]
                                     and abs(times[i] - times[anchor]) >= 2.5}  # fmt: skip
    # an episode with no clip far enough: uniform over the other clips instead
    idx = same_episode_negatives(y, clips, 50, 10.0, torch.Generator().manual_seed(0))
    assert not (idx == y.unsqueeze(1)).any()


def test_retrieval_accuracy_and_chance() -> None:
    x = torch.nn.functional.normalize(torch.randn(20, 8, generator=torch.Generator()), dim=1)
    r = retrieval_accuracy(x, x)
    assert r["top1"] == 1.0 and r["chance_top1"] == 0.05 and r["chance_top5"] == 0.25
    r = retrieval_accuracy(x, x.roll(1, 0))  # every match moved: the own key is never the best
    assert r["top1"] < 0.2


def test_loss_falls_and_outputs(run: tuple[Path, dict]) -> None:
    out, rec = run
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(0, 7))
    losses = [r["loss"] for r in rows[1:]]
    assert losses[-1] < 0.8 * losses[0], losses
    assert rec["objective"] == "Cross-AVID" and rec["frontend"] == "paper16k"
    a2v = rec["retrieval_after"]["audio_to_video"]
    assert a2v["n"] == 16 and a2v["chance_top1"] == 1 / 16
    assert (out / "loss.png").stat().st_size > 1000
    from safetensors import safe_open

    with safe_open(str(out / "encoders.safetensors"), framework="pt") as f:
        meta = f.metadata()
        keys = list(f.keys())
    assert meta["audio_avid_origin"] == "avid_in_domain"
    assert meta["audio_avid_run_id"] == rec["run_id"] and meta["audio_avid_frontend"] == "paper16k"
    assert keys and all(k.startswith("audio_avid.") for k in keys)


def test_encoder_loads_into_avid_and_frozen_audio(run, episodes: Path, tmp_path: Path) -> None:
    from safetensors.torch import load_file

    from ht_service.export import export_bundle
    from ht_service.policy import load_run
    from ht_service.policy.train import train

    out, rec = run
    enc = out / "encoders.safetensors"
    want = {k.removeprefix("audio_avid."): v for k, v in load_file(str(enc)).items()}
    tcfg = TrainConfig.tiny(epochs=1, num_threads=1)
    for variant in ("avid", "frozen_audio"):
        r = train(episodes, tmp_path / variant, ModelConfig.tiny(variant), tcfg, encoders=[enc],
                  progress=False)  # fmt: skip
        w = r["weights"]["audio"]
        assert w["origin"] == "avid_in_domain" and w["run_id"] == rec["run_id"]
        assert w["frontend"] == "paper16k" and r["weights"]["vision"]["origin"] == "random"
    # frozen: the trained policy's audio encoder is exactly the pre-trained one
    net, _cfg, norm = load_run(tmp_path / "frozen_audio")
    for k, v in want.items():
        torch.testing.assert_close(net.audio_encoder.state_dict()[k], v, rtol=0, atol=0)
    # the bundle's manifest says where the audio encoder came from
    bundle = export_bundle(net, _cfg, norm, tmp_path / "bundle", run_dir=tmp_path / "frozen_audio")
    m = json.loads((bundle / "manifest.json").read_text())
    assert m["weights"]["audio"]["origin"] == "avid_in_domain"
    assert rec["run_id"] in m["weights"]["audio"]["label"]
    # and so does the server's /v1/model (real uvicorn on 127.0.0.1)
    import httpx
    from live_service import Uvicorn, free_port

    srv = Uvicorn(bundle, free_port()).start()
    try:
        model = httpx.get(srv.url + "/v1/model", timeout=10).json()
    finally:
        srv.stop()
    assert model["weights"]["audio"]["run_id"] == rec["run_id"]
    assert model["weights"]["vision"]["origin"] == "random"


def test_resume_matches_an_uninterrupted_run(run, episodes: Path, tmp_path: Path) -> None:
    cfg = AvidConfig.tiny(epochs=2, clip_stride=2, batch_size=16, retrieval_n=16, num_threads=1)
    pretrain_avid(episodes, tmp_path / "full", cfg, progress=False)
    rec = pretrain_avid(episodes, tmp_path / "cut", cfg, progress=False, stop_after_epochs=1)
    assert rec["stopped"] == "interrupted"
    pretrain_avid(episodes, tmp_path / "cut", resume=True, progress=False)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)
    torch.testing.assert_close(a["memory"]["audio"], b["memory"]["audio"], rtol=0, atol=0)


def test_cma_stage_and_options_run(episodes: Path, tmp_path: Path) -> None:
    """The CMA stage from epoch 2, with same-episode negatives and the in-batch term."""
    cfg = AvidConfig.tiny(epochs=2, clip_stride=4, batch_size=16, cma=True, cma_start_epoch=2,
                          cma_pos_k=4, cma_num_negatives_within=8, same_episode_negatives=0.5,
                          in_batch_weight=1.0, loss="infonce", num_threads=1)  # fmt: skip
    rec = pretrain_avid(episodes, tmp_path / "cma", cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / "cma" / "metrics.jsonl").read_text().splitlines()]
    assert [r.get("cma") for r in rows[1:]] == [False, True]
    assert np.isfinite(rows[-1]["loss_cma"]) and rows[-1]["loss_cma"] > 0
    assert rec["objective"] == "AVID-CMA"


def test_avid_without_weights_is_an_error_naming_what_to_pass(episodes, tmp_path) -> None:
    from ht_service.cli import main
    from ht_service.policy.train import train

    for variant in ("avid", "frozen_audio"):
        with pytest.raises(ValueError, match=r"--encoders.*ht pretrain avid.*--variant scratch"):
            train(episodes, tmp_path / variant, ModelConfig.tiny(variant), progress=False)
    assert not (tmp_path / "avid").exists()  # refused before anything was written
    rc = main(["train", "--episodes", str(episodes), "--out", str(tmp_path / "x"),
               "--variant", "avid", "--config", "tiny"])  # fmt: skip
    assert rc == 2 and not (tmp_path / "x").exists()
    # the default variant is the honest one: scratch
    from ht_service.cli import build_parser

    args = build_parser().parse_args(["train", "--episodes", "e", "--out", "o"])
    assert args.variant == "scratch"


def test_audioset_weights_select_their_frontend(tmp_path: Path) -> None:
    from ht_service.policy.checkpoints import convert_weights
    from ht_service.policy.encoders import AVIDAudioEncoder
    from ht_service.policy.train import check_pretrained_audio

    sd = AVIDAudioEncoder(64).state_dict()
    torch.save({"model": {f"module.audio_model.{k}": v for k, v in sd.items()}},
               tmp_path / "AVID_Audioset_Cross-N1024_checkpoint.pth.tar")  # fmt: skip
    convert_weights(tmp_path / "enc.safetensors",
                    avid=tmp_path / "AVID_Audioset_Cross-N1024_checkpoint.pth.tar")  # fmt: skip
    cfg, info, by = check_pretrained_audio(ModelConfig.paper("avid"), tmp_path / "enc.safetensors")
    assert cfg.frontend_preset == "avid24k" and by == "weights"
    assert info["origin"] == "avid_audioset" and len(info["sha256"]) == 64
    # a frontend chosen on purpose is kept (and recorded as the user's)
    cfg, _, by = check_pretrained_audio(
        ModelConfig.paper("avid"), [tmp_path / "enc.safetensors"], frontend_chosen=True
    )
    assert cfg.frontend_preset == "paper16k" and by == "user"
