"""The evidence report's figures (matplotlib, Agg): the main comparison's bars and the ablation
panels. report.py decides what goes in them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["plot_ablations", "plot_main"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_main(cells: dict[tuple, Any], tasks, settings, variants, path: Path, what: str) -> None:
    """Bars per task and visual setting, one per variant. "success": `analysis.cell_stats`
    cells (seed-mean rate, hierarchical 95 % interval, one dot per training seed); "reward":
    `report.cell` cells (mean of per-seed rewards, ± std over seeds)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.8 * len(tasks), 3.8), squeeze=False)
    width = 0.8 / max(1, len(variants))
    for ax, task in zip(axes[0], tasks, strict=True):
        for j, v in enumerate(variants):
            xs, ys, err_lo, err_hi, dots = [], [], [], [], []
            for i, st in enumerate(settings):
                c = cells.get((task, st, v))
                if c is None:
                    continue
                x = i + (j - (len(variants) - 1) / 2) * width
                xs.append(x)
                if what == "success":
                    y = 100 * c["rate"]
                    err_lo.append(y - 100 * c["ci95"][0])
                    err_hi.append(100 * c["ci95"][1] - y)
                    dots += [(x, 100 * k / n) for k, n in c["per_seed"].values()]
                else:
                    y = c["reward_seed_mean"]
                    err_lo.append(c["reward_seed_std"])
                    err_hi.append(c["reward_seed_std"])
                ys.append(y)
            if xs:
                ax.bar(xs, ys, width * 0.9, label=v, yerr=[err_lo, err_hi], capsize=3)
            if dots:
                ax.scatter(*zip(*dots, strict=True), s=10, color="k", zorder=3)
        ax.set_xticks(range(len(settings)), [f"{s} visuals" for s in settings])
        ax.set_title(task)
        if what == "success":
            ax.set_ylim(0, 105)
            ax.set_ylabel("success % (hierarchical 95 %; dots: seeds)")
        else:
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("mean reward (± std over seeds)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_ablations(grid: list[list[tuple[str, list[tuple[str, Any]]]]], path: Path) -> None:
    """One row of panels per task, one panel per ablation."""
    plt = _plt()
    ncols = max(len(row) for row in grid)
    fig, axes = plt.subplots(
        len(grid), ncols, figsize=(3.6 * ncols, 3.2 * len(grid)), squeeze=False
    )
    for ax in axes.flat:
        ax.set_visible(False)
    for r, row in enumerate(grid):
        axes[r][0].set_ylabel("success % (95 % Wilson CI)")
        for c, panel in enumerate(row):
            _ablation_panel(axes[r][c], *panel)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ablation_panel(ax: Any, title: str, rows: list[tuple[str, Any]]) -> None:
    ax.set_visible(True)
    labels = [lab for lab, _ in rows]
    ys = [100 * c["success_rate"] for _, c in rows]
    lo = [y - 100 * c["ci95"][0] for y, (_, c) in zip(ys, rows, strict=True)]
    hi = [100 * c["ci95"][1] - y for y, (_, c) in zip(ys, rows, strict=True)]
    ax.bar(range(len(rows)), ys, 0.6, yerr=[lo, hi], capsize=3, color="tab:blue")
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
