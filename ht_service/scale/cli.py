"""``ht serve haproxy-config``: the HAProxy configuration for several server replicas."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["register"]


def _cmd_haproxy_config(args: argparse.Namespace) -> int:
    from ht_service.scale.haproxy import HAProxyOptions, parse_replicas, render_config

    try:
        text = render_config(
            parse_replicas(args.replicas),
            HAProxyOptions(
                bind=args.bind,
                check_interval_ms=args.check_interval_ms,
                fall=args.fall,
                rise=args.rise,
                tunnel_timeout_s=args.tunnel_timeout_s,
                token_env=args.token_env,
                stats_socket=args.stats_socket,
            ),
        )
    except ValueError as exc:
        print(f"ht serve haproxy-config: {exc}", file=sys.stderr)
        return 2
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def register(subparsers: Any) -> None:
    s = subparsers.add_parser("serve", help="serving tools (scale-out)")
    ssub = s.add_subparsers(dest="serve_command", required=True)
    h = ssub.add_parser(
        "haproxy-config",
        help="print an HAProxy config for several replicas (robot affinity, /readyz checks)",
    )
    h.add_argument(
        "--replicas",
        required=True,
        help="host:port,host:port,... of the `uvicorn ht_service:app` replicas "
        "(each may be name=host:port)",
    )
    h.add_argument("--bind", default="127.0.0.1:8080", help="the address robots connect to")
    h.add_argument("--check-interval-ms", type=int, default=500, help="health check period")
    h.add_argument("--fall", type=int, default=2, help="failed checks before a replica is down")
    h.add_argument("--rise", type=int, default=2, help="passed checks before it is up again")
    h.add_argument("--tunnel-timeout-s", type=int, default=3600, help="idle WebSocket limit")
    h.add_argument(
        "--token-env",
        metavar="VAR",
        help="the replicas have HT_TOKEN set: the checks send the token read from this "
        "environment variable of the haproxy process (the file does not hold it)",
    )
    h.add_argument("--stats-socket", metavar="PATH", help="HAProxy runtime API socket")
    h.add_argument("--out", metavar="PATH", help="write here instead of stdout")
    h.set_defaults(func=_cmd_haproxy_config)
