"""``python -m ht_service.bench serve [--json]``: serving benchmarks on the full-size model.

(a) ONNX Runtime vs torch eager, same inputs, same thread count (one full forward, batch 1);
(b) a streaming tick with the frame-embedding cache vs an uncached full forward (both from JPEG
    frames and raw capture audio, as the server receives them);
(c) WebSocket sessions against a real server process, each streaming 4 x 32 kHz audio and 30 Hz
    JPEG frames in real time and getting a chunk every h = 2 control steps (``--mode request``:
    the client sends ``act``; ``--mode tick``: the server ticks): latency from the message that
    completes the observation to the chunk received, p50/p99, as a fraction of the 66.7 ms
    budget; beside it the floor: the chunk's encoders and head alone, paced the same way;
(d) capacity: the same robots against one server per setting (cross-session batching off / on,
    float / int8 bundle, frame skipping), all started at once and measured in turn for each robot
    count, so every setting sees the same machine: the most robots served (p99 within the
    budget, at least 95 % of the chunks answered), throughput, and the server's encoder counters
    (passes, rows, batched calls, frames never encoded).

The model is ``ModelConfig.paper()`` with random weights (speed does not depend on the values),
exported once to a cache folder. Not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

# one module per part: (a) serve_forward.py, (b) serve_tick.py, (c) serve_latency.py,
# (d) serve_capacity.py; the bench bundle and the live robot and server: serve_common.py
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ht_service.bench.serve_capacity import part_d, print_capacity
from ht_service.bench.serve_common import build_paper_bundle
from ht_service.bench.serve_forward import bench_ort_vs_torch, print_forward
from ht_service.bench.serve_latency import part_c, print_latency
from ht_service.bench.serve_tick import bench_cached_tick, print_tick


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ht_service.bench serve", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per session count")
    parser.add_argument("--sessions", default="1,4,8")
    parser.add_argument(
        "--workers", type=int, default=None,
        help="server inference workers (default: the server's, CPUs // threads)",
    )  # fmt: skip
    parser.add_argument(
        "--mode", choices=("request", "tick"), default="request",
        help="(c): the client asks for each chunk, or the server ticks every h = 2 steps",
    )  # fmt: skip
    parser.add_argument(
        "--server-threads", type=int, default=None,
        help="server ONNX Runtime threads (default: the server's, min(4, CPUs))",
    )  # fmt: skip
    parser.add_argument(
        "--keep-warm", default="off,sessions",
        help="(c): the server's HT_KEEP_WARM modes to compare (default off,sessions)",
    )  # fmt: skip
    parser.add_argument("--cache", default=None, help="folder for the exported paper bundle")
    parser.add_argument("--parts", default="abc", help="which parts to run, of abcd (default abc)")
    parser.add_argument(
        "--robots",
        default="1,2,3,4,5,6",
        help="(d): robot counts to measure each setting at (default 1,2,3,4,5,6)",
    )
    parser.add_argument(
        "--batching", default="off,on", help="(d): HT_BATCH settings to compare (default off,on)"
    )
    parser.add_argument(
        "--precision",
        default="float",
        help="(d): bundles to compare, of float,int8 (int8: made with ht_service.quantize)",
    )
    parser.add_argument(
        "--frame-skip", default="on", help="(d): HT_FRAME_SKIP settings to compare (default on)"
    )
    parser.add_argument("--h", type=int, default=2, help="(d): a chunk every h control steps")
    parser.add_argument("--batch-wait-ms", type=float, default=None, help="(d): HT_BATCH_WAIT_MS")
    parser.add_argument("--batch-max", type=int, default=None, help="(d): HT_BATCH_MAX")
    parser.add_argument(
        "--model", choices=("paper", "tiny"), default="paper",
        help="model size (tiny: a quick check of the benchmark itself)",
    )  # fmt: skip
    args = parser.parse_args(argv)

    from ht_service.synthetic import write_synthetic_dataset

    cache = Path(args.cache or Path(tempfile.gettempdir()) / "ht-bench-serve")
    cache.mkdir(parents=True, exist_ok=True)
    eps_dir = cache / "episodes"
    episodes = sorted(eps_dir.glob("*.h5")) or write_synthetic_dataset(eps_dir, 1, seed=0)
    t0 = time.perf_counter()
    net, _cfg, _norm, bundle = build_paper_bundle(cache, episodes, args.model)
    from ht_service.policy import count_parameters

    out: dict[str, Any] = {
        "model": {"config": args.model, "parameters": count_parameters(net)["total"]},
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
        "bundle_seconds": time.perf_counter() - t0,
    }
    if "a" in args.parts:
        out["a_ort_vs_torch"] = bench_ort_vs_torch(net, bundle, args.threads, args.reps)
    if "b" in args.parts:
        out["b_cached_tick"] = bench_cached_tick(bundle, episodes[0], args.threads, args.reps)
    if "c" in args.parts:
        out["c"] = part_c(parser, args, bundle, episodes[0])
    if "d" in args.parts:
        out["d_capacity"] = part_d(parser, args, cache, bundle, episodes[0])
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"model: {args.model}, {out['model']['parameters'] / 1e6:.1f} M parameters")
    a, b = out.get("a_ort_vs_torch"), out.get("b_cached_tick")
    if not args.json and a:
        print_forward(a)
    if not args.json and b:
        print_tick(b)
    for m, part in ({} if args.json else out.get("c", {})).items():
        print_latency(m, part["floor"], part["ws_sessions"])
    if not args.json and "d_capacity" in out:
        print_capacity(out["d_capacity"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
