#!/usr/bin/env python3
"""A PNG grid of the simulated tasks: one row per task and visual setting (train, test), one
column per moment of the scripted expert's episode (start, first contact, end).

Renders at the camera's full resolution (480 x 640) with the nominal expert through the task's
safety layer, as `ht sim demos` does, and downsizes each tile (default 240 x 320).

    python3 scripts/sim-grid.py --out docs/img/sim-grid.png [--seed 4] [--tile 240x320]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before MuJoCo is first imported

import numpy as np
from PIL import Image, ImageDraw

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FULL = (480, 640)
CONTACT_N = 1.0  # the "contact" tile: the first control step with this much tool force


def episode_frames(name: str, setting: str, seed: int) -> list[np.ndarray]:
    """[start, contact, end] images (FULL resolution) of the nominal expert's episode."""
    from client.sim.expert import make_expert
    from client.sim.runner import make_safety
    from client.sim.tasks import make_task

    task = make_task(name, render_size=FULL)
    try:
        task.reset(seed, setting)
        expert, safety = make_expert(task, vary=False), make_safety(task)
        frames = [task.sim.render_rgb()]
        rate = task.arm.control_rate_hz
        k, tail = 0, 0
        try:
            while not task.done() and tail < round(0.5 * rate):
                safety.step(expert.act())
                k += 1
                task.clock.sleep_until(k / rate)
                if len(frames) == 1 and task.sim.tool_force_n > CONTACT_N:
                    frames.append(task.sim.render_rgb())
                tail += expert.finished
        finally:
            safety.stop("grid end")
        if len(frames) == 1:
            raise RuntimeError(f"{name}/{setting}: the expert never touched")
        frames.append(task.sim.render_rgb())
        print(f"{name} {setting}: success={task.success()} {task.metrics()}", flush=True)
        return frames
    finally:
        task.close()


def grid(tasks, seed: int, tile: tuple[int, int]) -> Image.Image:
    h, w = tile
    label_w, head_h = 120, 24
    rows = [(t, s) for t in tasks for s in ("train", "test")]
    out = Image.new("RGB", (label_w + 3 * w, head_h + len(rows) * h), "white")
    draw = ImageDraw.Draw(out)
    for j, col in enumerate(("start", "contact", "end")):
        draw.text((label_w + j * w + w // 2 - 20, 6), col, fill="black")
    for i, (name, setting) in enumerate(rows):
        y = head_h + i * h
        draw.text((8, y + h // 2 - 12), f"{name}\n{setting}", fill="black")
        for j, img in enumerate(episode_frames(name, setting, seed)):
            small = Image.fromarray(img).resize((w, h), Image.Resampling.LANCZOS)
            out.paste(small, (label_w + j * w, y))
    return out


def main(argv: list[str] | None = None) -> int:
    from client.sim.tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/img/sim-grid.png"))
    p.add_argument("--seed", type=int, default=4, help="episode seed (hidden geometry, looks)")
    p.add_argument("--tile", default="240x320", help="tile size HEIGHTxWIDTH")
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")
    args = p.parse_args(argv)
    try:
        tile = tuple(int(v) for v in args.tile.lower().split("x"))
        if len(tile) != 2 or min(tile) <= 0:
            raise ValueError
    except ValueError:
        p.error(f"--tile must be HEIGHTxWIDTH, e.g. 240x320, got {args.tile!r}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown or not tasks:
        p.error(f"--tasks must name tasks among {sorted(TASKS)}, got {args.tasks!r}")
    img = grid(tasks, args.seed, tile)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    img.save(args.out, optimize=True)
    print(f"wrote {args.out} ({img.width} x {img.height})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
