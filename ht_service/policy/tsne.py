"""The paper's t-SNE figure: fused transformer outputs along trajectories, one colour per
setting, light to dark over time (PCA initialisation, fixed seed: the same figure every run)."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

__all__ = ["embed_episodes", "tsne_figure"]

_CMAPS = ("Blues", "Oranges", "Greens", "Purples", "Reds", "Greys", "YlOrBr", "PuRd")


def embed_episodes(
    run: str | Path,
    episodes: Any,
    frontend: ModuleType | None = None,
    batch_size: int = 64,
    step_stride: int = 1,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """(N, n_tokens * d) fused embeddings and, per row, its episode, setting, step, progress."""
    from ht_service.policy.dataset import (
        StepDataset,
        apply_audio_normalization,
        load_episode_data,
        load_folder,
        load_frontend,
    )
    from ht_service.policy.run import load_run

    net, cfg, norm = load_run(run)
    fcfg = None
    if cfg.has_audio:
        fe = frontend or load_frontend()
        if norm.frontend is None:
            raise ValueError(f"{run}: the run's normalization has no frontend config")
        fcfg = fe.FrontendConfig.from_dict(norm.frontend).without_normalization()
    paths, _bad = load_folder(episodes)
    if not paths:
        raise ValueError(f"no usable episodes in {episodes!s}")
    data = [load_episode_data(p, cfg, fcfg, frontend) for p in paths]
    apply_audio_normalization(data, norm, fcfg, frontend)
    ds = StepDataset(data, cfg, norm)
    rows = np.arange(0, len(ds), max(1, int(step_stride)))
    embs = []
    with torch.no_grad():
        for s in range(0, len(rows), batch_size):
            b = ds.batch(rows[s : s + batch_size])
            embs.append(net.embed(b["images"], b["spec"]).numpy())
    info = []
    for ei, t in ds.index[rows]:
        e = data[ei]
        info.append(
            {"episode": e.name, "setting": e.setting, "step": int(t),
             "progress": float(t) / max(e.n_steps - 1, 1)}
        )  # fmt: skip
    ds.close()
    return np.concatenate(embs, axis=0), info


def tsne_figure(
    run: str | Path,
    episodes: Any,
    out: str | Path,
    *,
    perplexity: float = 30.0,
    seed: int = 0,
    step_stride: int = 1,
    frontend: ModuleType | None = None,
) -> dict[str, Any]:
    """Embed, run t-SNE (init='pca', random_state=seed) and save the scatter plot as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    x, info = embed_episodes(run, episodes, frontend, step_stride=step_stride)
    if x.shape[0] < 3:
        raise ValueError(f"t-SNE needs at least 3 points, got {x.shape[0]}")
    perp = min(float(perplexity), (x.shape[0] - 1) / 3.0)
    y = TSNE(n_components=2, init="pca", random_state=seed, perplexity=perp).fit_transform(
        x.astype(np.float64)
    )
    settings = sorted({i["setting"] for i in info})
    fig, ax = plt.subplots(figsize=(6, 5))
    for k, s in enumerate(settings):
        sel = np.array([i["setting"] == s for i in info])
        prog = np.array([i["progress"] for i in info])[sel]
        cmap = plt.get_cmap(_CMAPS[k % len(_CMAPS)])
        ax.scatter(y[sel, 0], y[sel, 1], c=cmap(0.25 + 0.75 * prog), s=12, label=s)
    ax.set_title("t-SNE of fused transformer outputs (light = start, dark = end)")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(title="setting", loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return {"points": int(x.shape[0]), "settings": settings, "out": str(out),
            "embedding": y}  # fmt: skip
