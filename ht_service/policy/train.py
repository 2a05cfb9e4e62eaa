"""Behaviour-cloning training with the paper's recipe (see docs/training.md).

Reproducibility: the model is initialised from ``seed``; each epoch's shuffling and augmentation
draw from a generator seeded with (seed, epoch); dropout draws from torch's global generator,
whose state is saved with every epoch. So a run resumed from ``last.pt`` produces the same
weights as one that was never interrupted (on the same machine and thread count).
"""

from __future__ import annotations

import json
import logging
import math
import platform
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

from ht_service.policy.checkpoints import encoders_info, load_pretrained_with_provenance
from ht_service.policy.config import AUDIO_PRETRAINED_VARIANTS, ModelConfig, TrainConfig
from ht_service.policy.dataset import (
    StepDataset,
    apply_audio_normalization,
    compute_normalization,
    load_episode_data,
    load_folder,
    make_frontend_config,
    spec_storage_dtype,
    split_episodes,
)
from ht_service.policy.model import PolicyNet, count_parameters
from ht_service.policy.normalization import Normalization
from ht_service.policy.run import MODEL_FORMAT, atomic_torch_save, load_resume_state

__all__ = ["check_pretrained_audio", "masked_mse", "train"]

log = logging.getLogger(__name__)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the valid (unmasked) future steps and all action dims."""
    m = mask[..., None]
    denom = (m.sum() * pred.shape[-1]).clamp_min(1.0)
    return (((pred - target) ** 2) * m).sum() / denom


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))


def _evaluate(net: PolicyNet, ds: StepDataset, batch_size: int, device: torch.device) -> float:
    if len(ds) == 0:
        return float("nan")
    net.eval()
    total = 0.0
    count = 0.0
    with torch.no_grad():
        for start in range(0, len(ds), batch_size):
            rows = np.arange(start, min(start + batch_size, len(ds)))
            b = ds.batch(rows, augment=False)
            spec = None if b["spec"] is None else b["spec"].to(device)
            pred = net(b["images"].to(device), spec)
            m = b["mask"].to(device)
            err = (((pred - b["target"].to(device)) ** 2) * m[..., None]).sum()
            total += float(err)
            count += float(m.sum()) * pred.shape[-1]
    return total / max(count, 1.0)


def _plot(metrics: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not metrics:
        return
    ep = [m["epoch"] for m in metrics]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.plot(ep, [m["train_loss"] for m in metrics], label="train")
    val = [m["val_loss"] for m in metrics]
    if any(v is not None and math.isfinite(v) for v in val):
        ax1.plot(ep, [np.nan if v is None else v for v in val], label="validation")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("MSE (normalised actions)")
    ax1.set_yscale("log")
    ax1.legend()
    ax1.set_title("behaviour-cloning loss")
    ax2.plot(ep, [m["lr"] for m in metrics])
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("learning rate")
    ax2.set_title("schedule")
    fig.tight_layout()
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out)


def _read_metrics(path: Path, up_to_epoch: int) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            if row["epoch"] <= up_to_epoch:
                rows.append(row)
    return rows


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


AVID_AUDIO_VARIANTS = ("avid", "frozen_audio", "mlp_fusion")  # variants with the AVID encoder


def check_pretrained_audio(
    cfg: ModelConfig, encoders: Any = None, frontend_chosen: bool = False
) -> tuple[ModelConfig, dict[str, Any] | None, str]:
    """Before any data is read: refuse ``avid`` / ``frozen_audio`` without AVID audio weights,
    and select the frontend the weights were trained on (AudioSet AVID: ``avid24k``) unless
    ``frontend_chosen`` (the user passed one). Returns the config to train, the AVID audio
    provenance (or None) and who chose the frontend (``weights``, ``user`` or ``default``)."""
    info = encoders_info(encoders).get("audio") if encoders else None
    if cfg.variant in AUDIO_PRETRAINED_VARIANTS and info is None:
        given = "no --encoders" if not encoders else "--encoders without AVID audio weights"
        raise ValueError(
            f"variant {cfg.variant!r} means a pretrained AVID audio encoder, but {given} was "
            "given. Pass --encoders with AVID audio weights: RUN/encoders.safetensors from "
            "`ht pretrain avid` (in-domain), or `ht policy convert-weights --avid "
            "AVID_Audioset_Cross-N1024_checkpoint.pth.tar --out FILE` (AudioSet); for the same "
            "network with a random audio encoder use --variant scratch"
        )
    chosen_by = "user" if frontend_chosen else "default"
    if info is None or cfg.variant not in AVID_AUDIO_VARIANTS:
        return cfg, None, chosen_by
    trained_on = info.get("frontend_trained_on")
    if trained_on and trained_on != cfg.frontend_preset:
        if frontend_chosen:
            log.warning(
                "the AVID audio weights were trained on the %r frontend; training them on %r as "
                "asked (--frontend)", trained_on, cfg.frontend_preset,
            )  # fmt: skip
        else:
            log.info("AVID audio weights trained on %r: using that frontend", trained_on)
            cfg = cfg.replace(frontend_preset=trained_on)
            chosen_by = "weights"
    elif trained_on and not frontend_chosen:
        chosen_by = "weights"
    return cfg, info, chosen_by


def train(
    episodes: str | Path | list,
    out: str | Path,
    cfg: ModelConfig | None = None,
    tcfg: TrainConfig | None = None,
    *,
    encoders: str | Path | None = None,
    byola: str | Path | None = None,
    resume: bool = False,
    stop_after_epochs: int | None = None,
    progress: bool = True,
    device: str | None = None,
    frontend: ModuleType | None = None,
    frontend_chosen: bool = False,
) -> dict[str, Any]:
    """Train a policy on a folder of episodes into run folder ``out``; returns the record.

    ``encoders``: one or several converted encoder files (``--encoders``); ``avid`` and
    ``frozen_audio`` require AVID audio weights among them (:func:`check_pretrained_audio`),
    whose training frontend is selected unless ``frontend_chosen``. ``stop_after_epochs`` ends
    the process-level loop early as an interruption would (tests and time-boxed jobs);
    ``resume`` continues from ``out/last.pt``.
    """
    out = Path(out)
    last_path = out / "last.pt"
    state: dict[str, Any] | None = None
    if resume:
        state = load_resume_state(out)
        cfg = ModelConfig.from_dict(state["model_config"])
        tcfg = TrainConfig.from_dict(state["train_config"])
    cfg = cfg or ModelConfig.paper()
    tcfg = tcfg or TrainConfig.paper()
    frontend_chosen_by = "default"
    if state is None:
        cfg, _, frontend_chosen_by = check_pretrained_audio(cfg, encoders, frontend_chosen)
    if tcfg.num_threads:
        torch.set_num_threads(int(tcfg.num_threads))
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()

    # -- data ------------------------------------------------------------------------------
    paths, bad = load_folder(episodes)
    for err in bad:
        log.warning("skipping unusable episode: %s", err)
    if not paths:
        raise ValueError(f"no usable episodes in {episodes!s} ({len(bad)} unusable)")
    from ht_service.episodes import EpisodeReader

    with EpisodeReader(paths[0]) as r0:
        first_md = r0.meta["metadata"]
    fcfg = make_frontend_config(cfg, first_md, frontend) if cfg.has_audio else None
    data = [load_episode_data(p, cfg, fcfg, frontend) for p in paths]
    by_name = {d.name: d for d in data}
    if len(by_name) != len(data):
        names = sorted({d.name for d in data if sum(x.name == d.name for x in data) > 1})
        raise ValueError(f"episode file names must be unique, repeated: {names}")
    if state is not None:
        train_names, val_names = state["split"]["train"], state["split"]["val"]
        missing = sorted(set(train_names + val_names) - set(by_name))
        if missing:
            raise ValueError(f"--resume: episodes of the original run are missing: {missing}")
        norm = Normalization.from_dict(state["normalization"])
    else:
        train_names, val_names = split_episodes(
            list(by_name), tcfg.val_fraction, tcfg.seed, tcfg.min_val_episodes
        )
        if tcfg.max_train_episodes is not None and tcfg.max_train_episodes < len(train_names):
            if tcfg.max_train_episodes <= 0:
                raise ValueError(
                    f"max_train_episodes must be positive, got {tcfg.max_train_episodes}"
                )
            keep = np.random.default_rng(tcfg.seed + 1).permutation(len(train_names))
            train_names = sorted(train_names[i] for i in keep[: tcfg.max_train_episodes])
        norm = compute_normalization([by_name[n] for n in train_names], tcfg, fcfg)
    used = [by_name[n] for n in train_names + val_names]
    n_values = sum(0 if d.raw_spec is None else d.raw_spec.size for d in used)
    apply_audio_normalization(used, norm, fcfg, frontend, spec_storage_dtype(n_values))
    train_ds = StepDataset([by_name[n] for n in train_names], cfg, norm, tcfg)
    val_ds = StepDataset([by_name[n] for n in val_names], cfg, norm, tcfg)
    if not val_names:
        log.warning("only one episode: validating on the training episode")
        val_ds = StepDataset([by_name[n] for n in train_names], cfg, norm, tcfg)

    # -- model -----------------------------------------------------------------------------
    torch.manual_seed(tcfg.seed)
    net = PolicyNet(cfg)
    pretrained: dict[str, str] = {}
    if state is None:
        pretrained, weights = load_pretrained_with_provenance(
            net, encoders=encoders, byola=byola, audio=cfg.variant != "scratch"
        )
        if cfg.has_audio and "audio" not in pretrained and cfg.variant != "scratch":
            log.warning(
                "variant %r: no pretrained audio weights given; audio encoder starts random",
                cfg.variant,
            )
        if "vision" not in pretrained:
            log.warning("no R3M vision weights given (--encoders): vision encoder starts random")
        if weights["audio"] is not None:
            weights["audio"]["frontend"] = cfg.audio_preset
            weights["audio"]["frontend_chosen_by"] = frontend_chosen_by
    else:
        pretrained = state.get("pretrained", {})
        weights = state.get("weights") or {}
    net.to(dev)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=tcfg.epochs, eta_min=tcfg.eta_min)
    start_epoch = 1
    best_val = math.inf
    best_epoch = 0
    bad_epochs = 0
    if state is not None:
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch = int(state["epoch"]) + 1
        best_val = float(state["best_val"])
        best_epoch = int(state["best_epoch"])
        bad_epochs = int(state["bad_epochs"])

    config_doc = {
        "model": cfg.to_dict(),
        "train": tcfg.to_dict(),
        "variant": cfg.variant,
        "split": {"train": train_names, "val": val_names},
        "episodes": str(episodes),
    }
    (out / "config.json").write_text(json.dumps(config_doc, indent=2))
    norm.save(out / "normalization.json")
    metrics_path = out / "metrics.jsonl"
    metrics = _read_metrics(metrics_path, start_epoch - 1)
    metrics_path.write_text("".join(json.dumps(m) + "\n" for m in metrics))

    from tqdm import tqdm

    stopped = "epochs"
    last_plot = 0.0
    epoch = start_epoch - 1
    for epoch in range(start_epoch, tcfg.epochs + 1):
        if bad_epochs >= tcfg.patience:
            stopped = "early"
            break
        t0 = time.time()
        net.train()
        gen = _epoch_generator(tcfg.seed, epoch)
        order = torch.randperm(len(train_ds), generator=gen).numpy()
        total = 0.0
        count = 0
        n_batches = max(1, math.ceil(len(order) / tcfg.batch_size))
        bar = tqdm(
            range(n_batches),
            desc=f"epoch {epoch}/{tcfg.epochs}",
            disable=not progress,
            leave=False,
            file=sys.stderr,
        )
        for bi in bar:
            rows = order[bi * tcfg.batch_size : (bi + 1) * tcfg.batch_size]
            b = train_ds.batch(rows, augment=True, generator=gen)
            spec = None if b["spec"] is None else b["spec"].to(dev)
            pred = net(b["images"].to(dev), spec)
            loss = masked_mse(pred, b["target"].to(dev), b["mask"].to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
            opt.step()
            total += float(loss.detach()) * len(rows)
            count += len(rows)
            bar.set_postfix(loss=f"{total / count:.4f}")
        bar.close()
        lr = opt.param_groups[0]["lr"]
        sched.step()
        train_loss = total / max(count, 1)
        val_loss = _evaluate(net, val_ds, tcfg.batch_size, dev)
        improved = val_loss < best_val
        if improved:
            best_val, best_epoch, bad_epochs = val_loss, epoch, 0
            best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
            atomic_torch_save(
                {
                    "format": MODEL_FORMAT,
                    "version": 1,
                    "state_dict": best_state,
                    "config": cfg.to_dict(),
                    "normalization": norm.to_dict(),
                    "train_config": tcfg.to_dict(),
                    "epoch": epoch,
                    "val_loss": val_loss,
                },
                out / "model.pt",
            )
        else:
            bad_epochs += 1
        row = {
            "epoch": epoch,
            "train_loss": train_loss,
            "val_loss": _jsonable(val_loss),
            "lr": lr,
            "best": improved,
            "time_s": round(time.time() - t0, 3),
        }
        atomic_torch_save(
            {
                "epoch": epoch,
                "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "best_val": best_val,
                "best_epoch": best_epoch,
                "bad_epochs": bad_epochs,
                "model_config": cfg.to_dict(),
                "train_config": tcfg.to_dict(),
                "split": {"train": train_names, "val": val_names},
                "normalization": norm.to_dict(),
                "pretrained": pretrained,
                "weights": weights,
            },
            last_path,
        )
        metrics.append(row)
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        final = epoch == tcfg.epochs or (
            stop_after_epochs is not None and epoch - start_epoch + 1 >= stop_after_epochs
        )
        if final or time.time() - last_plot > 10.0:  # plotting every epoch would cost seconds
            _plot(metrics, out / "loss.png")
            last_plot = time.time()
        if progress:
            print(
                f"epoch {epoch}: train {train_loss:.4f}  val {val_loss:.4f}"
                + ("  (best)" if improved else ""),
                file=sys.stderr,
            )
        if stop_after_epochs is not None and epoch - start_epoch + 1 >= stop_after_epochs:
            stopped = "interrupted"
            break
    if stopped == "early" or not (out / "loss.png").exists():
        _plot(metrics, out / "loss.png")
    train_ds.close()
    val_ds.close()

    record = {
        "variant": cfg.variant,
        "epochs_completed": epoch if stopped != "early" else epoch - 1,
        "stopped": stopped,
        "best_epoch": best_epoch,
        "best_val_loss": _jsonable(best_val),
        "final_train_loss": metrics[-1]["train_loss"] if metrics else None,
        "n_train_episodes": len(train_names),
        "n_val_episodes": len(val_names),
        "step_stride": tcfg.step_stride,
        "n_train_samples": len(train_ds),
        "n_train_steps": sum(by_name[n].n_steps for n in train_names),
        "n_val_samples": len(val_ds),
        "skipped_episodes": bad,
        "pretrained": pretrained,
        "weights": weights,
        "parameters": count_parameters(net),
        "device": str(dev),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "wall_s": round(time.time() - t_start, 3),
    }
    (out / "training.json").write_text(json.dumps(record, indent=2))
    return record
