"""Subprocess jobs the evidence pipeline needs beyond the `ht` commands.

`python -m ht_service.evidence.jobs byola --episodes DIR --out DIR --config tiny|paper
[--epochs N] [--batch-size N] [--window-stride N] [--threads N]`: BYOL-A in-domain pre-training
through `ht_service.policy.byola.pretrain_byola`, as `ht train-byola` does, plus the
`ByolConfig.window_stride` field (one window every N control steps), which `ht train-byola`
does not expose and without which BYOL-A alone would take most of the compact preset's budget
(consecutive 30 Hz windows overlap by 97 %, so a stride loses little).
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ht_service.evidence.jobs")
    sub = parser.add_subparsers(dest="job", required=True)
    b = sub.add_parser("byola")
    b.add_argument("--episodes", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--config", choices=("paper", "tiny"), default="paper")
    b.add_argument("--epochs", type=int)
    b.add_argument("--batch-size", type=int)
    b.add_argument("--window-stride", type=int)
    b.add_argument("--threads", type=int)
    args = parser.parse_args(argv)

    from ht_service.policy.byola import pretrain_byola
    from ht_service.policy.config import ByolConfig

    overrides: dict = {}
    for key in ("epochs", "batch_size", "window_stride"):
        value = getattr(args, key)
        if value is not None:
            if value < 1:
                raise SystemExit(f"--{key.replace('_', '-')} must be >= 1, got {value}")
            overrides[key] = value
    if args.threads:
        overrides["num_threads"] = args.threads
    cfg = ByolConfig.named(args.config, **overrides)
    record = pretrain_byola(args.episodes, args.out, cfg, progress=False)
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
