"""Admission control against a real server (docs/serving.md, *Capacity and admission*).

Starts ``python -m ht_service.server`` on a bundle (default: the paper-size model with random
weights, exported once into ``--cache`` by ht_service/bench/serve_common.py, the serving
bench's; with ``--precision int8`` its int8 copy), then runs ``--robots`` robots that each
stream 30 Hz frames and audio and ask for a chunk every ``--h`` steps (the bench's session),
started ``--stagger`` seconds apart, with admission on: how many the server admits, and whether
those it admitted were served (p99 within the 66.7 ms budget, >= 95 % of their chunks
answered). Then, with ``HT_ADMISSION=0``, one robot more than it admitted, started the same
way: whether the server would have served that many (if so, admission was cautious by a robot
at least). Each setting of ``--batching`` (``HT_BATCH``) and ``--precision`` gets its own
server; frame skipping is the server's default (on). Prints per setting the server's capacity
as admission saw it (``/readyz`` while the last robot streams: load, the encoder rows a call
it assumed, the sessions' encoded share of frames) and per robot: admitted or the 1013 reason,
chunks, p50 and p99 latency against the budget; then one summary line per setting.

    python scripts/admission-bench.py --robots 4 --duration 20              # paper model
    python scripts/admission-bench.py --precision float,int8 --h 3 --robots 5 --json
    python scripts/admission-bench.py --model tiny --robots 4 --duration 5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any


def _run(
    bundle: Path,
    episode: Path,
    robots: int,
    duration: float,
    stagger: float,
    admission: str,
    batching: str,
    h: int,
) -> dict[str, Any]:
    import httpx
    import websockets

    from ht_service.bench.serve_common import BUDGET_MS, pct, robot_session, start_server
    from ht_service.episodes import EpisodeReader
    from ht_service.evidence.server import free_port

    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HT_")}
    env.update(
        HT_BUNDLE=str(bundle),
        HT_PORT=str(port),
        HT_ADMISSION=admission,
        HT_BATCH="1" if batching == "on" else "0",
    )
    proc = start_server(env, port, timeout_s=180)
    try:
        base = f"http://127.0.0.1:{port}"
        at_start = httpx.get(base + "/readyz").json()["capacity"]
        reader = EpisodeReader(episode)
        _ = reader.audio
        url = f"ws://127.0.0.1:{port}/v1/stream"
        results: list[dict] = []
        seen: dict[str, Any] = {}

        async def robot(k: int) -> None:
            await asyncio.sleep(k * stagger)
            lat: list[float] = []
            info: dict = {}
            row: dict[str, Any] = {"robot": k}
            try:
                await robot_session(url, reader, duration, lat, info, "request", h)
                row["admitted"] = True
            except websockets.ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd else None
                reason = exc.rcvd.reason if exc.rcvd else ""
                row.update(admitted=False, close=code, reason=reason)
            if lat:
                expected = max(1, int(info.get("expected", 0)))
                row.update(
                    chunks=len(lat),
                    chunks_expected=expected,
                    p50_ms=round(pct(lat, 50), 1),
                    p99_ms=round(pct(lat, 99), 1),
                    p99_fraction_of_budget=round(pct(lat, 99) / BUDGET_MS, 2),
                    errors=info.get("errors", 0),
                    served=pct(lat, 99) <= BUDGET_MS and len(lat) >= 0.95 * expected,
                )
            results.append(row)

        async def watch() -> None:
            # what admission saw once every robot has asked (and the admitted ones stream)
            await asyncio.sleep((robots - 1) * stagger + min(3.0, duration / 2))
            async with httpx.AsyncClient() as client:
                seen.update((await client.get(base + "/readyz")).json()["capacity"])

        async def main() -> None:
            await asyncio.gather(watch(), *(robot(k) for k in range(robots)))

        asyncio.run(main())
        rows = sorted(results, key=lambda r: r["robot"])
        admitted = [r for r in rows if r["admitted"]]
        return {
            "admission": admission,
            "batching": batching,
            "h": h,
            "robots": len(rows),
            "admitted": len(admitted),
            "all_admitted_served": bool(admitted) and all(r.get("served") for r in admitted),
            "capacity_at_start": at_start,
            "capacity_while_streaming": seen,
            "per_robot": rows,
            "load_average_1min": os.getloadavg()[0],
        }
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def _summary(name: str, on: dict[str, Any], more: dict[str, Any] | None) -> str:
    admitted = [r for r in on["per_robot"] if r["admitted"]]
    p99 = max((r.get("p99_ms", float("nan")) for r in admitted), default=float("nan"))
    seen = on["capacity_while_streaming"] or on["capacity_at_start"]
    text = (
        f"{name}: admitted {on['admitted']} of {on['robots']} (worst admitted p99 {p99:.0f} ms, "
        f"{'all served' if on['all_admitted_served'] else 'NOT all served'}; admission assumed "
        f"{seen['batching']['expected_rows_per_call']} rows a call, encoded share "
        f"{seen['frame_skip']['encoded_fraction_sessions'] or 'none measured'})"
    )
    if more is not None:
        worst = max((r.get("p99_ms", float("nan")) for r in more["per_robot"]), default=0.0)
        text += (
            f"; {more['robots']} robots with admission off: worst p99 {worst:.0f} ms, "
            f"{'served' if more['all_admitted_served'] else 'not served'}"
        )
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("paper", "tiny"), default="paper")
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--stagger", type=float, default=1.0)
    parser.add_argument("--h", type=int, default=2, help="a chunk every h control steps")
    parser.add_argument("--batching", default="off,on", help="HT_BATCH settings (off,on)")
    parser.add_argument("--precision", default="float", help="float and/or int8 (float,int8)")
    parser.add_argument(
        "--one-more", choices=("yes", "no"), default="yes",
        help="also run one robot more than admitted with HT_ADMISSION=0 (default yes)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the full results as JSON")
    parser.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "ht-bench-serve"))
    args = parser.parse_args(argv)

    from ht_service.bench.serve_common import build_paper_bundle, int8_bundle
    from ht_service.synthetic import write_synthetic_dataset

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    eps_dir = cache / "episodes"
    episodes = sorted(eps_dir.glob("*.h5")) or write_synthetic_dataset(eps_dir, 1, seed=0)
    _, _, _, bundle = build_paper_bundle(cache, episodes, args.model)
    bundles = {"float": bundle}
    precisions = [p for p in args.precision.split(",") if p]
    if "int8" in precisions:
        bundles["int8"] = int8_bundle(cache, bundle, args.model)
    out, lines = [], []
    for prec in precisions:
        for batching in [b for b in args.batching.split(",") if b]:
            common = (args.duration, args.stagger)
            on = _run(bundles[prec], episodes[0], args.robots, *common, "1", batching, args.h)
            on["precision"] = prec
            more = None
            if args.one_more == "yes":
                n = on["admitted"] + 1
                more = _run(bundles[prec], episodes[0], n, *common, "0", batching, args.h)
                more["precision"] = prec
            out.append({"admission_on": on, "one_more_admission_off": more})
            lines.append(_summary(f"{prec}, batching {batching}, h {args.h}", on, more))
            print(lines[-1], file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
