"""(a) of ``python -m ht_service.bench serve``: ONNX Runtime vs torch eager on the bench model,
one full forward at batch 1, same inputs and thread count, run alternately so both see the same
machine load."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ht_service.bench.serve_common import ratios, summarize
from ht_service.bench.timing import time_interleaved

__all__ = ["bench_ort_vs_torch", "print_forward"]


def bench_ort_vs_torch(net: Any, bundle: Path, threads: int, reps: int) -> dict[str, Any]:
    import torch

    from ht_service.runtime import BundlePolicy

    torch.set_num_threads(threads)
    policy = BundlePolicy(bundle, threads=threads)
    rng = np.random.default_rng(1)
    s = policy.manifest["image"]["crop"]
    shape = policy.manifest["graphs"]["audio"]["inputs"][0]["shape"]
    images = rng.uniform(0, 255, (1, 4, 3, s, s)).astype(np.float32)
    spec = rng.normal(0, 1, (1, 1, int(shape[2]), int(shape[3]))).astype(np.float32)
    ti, ts = torch.from_numpy(images), torch.from_numpy(spec)

    def run_torch() -> None:
        with torch.inference_mode():
            net(ti, ts)

    def run_ort() -> None:
        fe = policy.embed_frames(images[0])
        ae = policy.embed_audio(spec)
        policy.head_normalized(fe[None], ae)

    with torch.inference_mode():
        times = time_interleaved({"torch": run_torch, "ort": run_ort}, reps)
    t_torch, t_ort = times["torch"], times["ort"]
    with torch.inference_mode():
        ref = net(ti, ts).numpy()
    fe = policy.embed_frames(images[0])
    got = policy.head_normalized(fe[None], policy.embed_audio(spec))
    return {
        "threads": threads,
        "torch_eager": summarize(t_torch),
        "onnxruntime": summarize(t_ort),
        **ratios("speedup", t_torch, t_ort),
        "max_abs_diff": float(np.max(np.abs(got - ref))),
    }


def print_forward(a: dict[str, Any]) -> None:
    print(
        f"(a) full forward, {a['threads']} threads, median (min): torch eager "
        f"{a['torch_eager']['median_ms']:.1f} ({a['torch_eager']['min_ms']:.1f}) ms, "
        f"ONNX Runtime {a['onnxruntime']['median_ms']:.1f} "
        f"({a['onnxruntime']['min_ms']:.1f}) ms -> {a['speedup_median']:.2f}x "
        f"({a['speedup_min']:.2f}x); max abs diff {a['max_abs_diff']:.1e}"
    )
