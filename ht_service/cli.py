"""The `ht` command. Each area registers its own subcommands; handlers import lazily so that
`ht --help` stays fast and torch is only imported by the commands that need it."""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that define `register(subparsers)`; each adds its subcommands with
# `set_defaults(func=handler)` where `handler(args) -> int`.
COMMAND_MODULES = (
    "ht_service.episodes_cli",
    "ht_service.policy.cli",
    "ht_service.bundle_cli",
    "ht_service.scale.cli",
    "client.sim.cli",
    "ht_service.evidence.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ht", description="hearing-touch command line")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue  # an area that is not installed (e.g. the simulator extra)
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
