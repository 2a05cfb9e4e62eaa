"""Dispatches `python -m ht_service.bench SUBCOMMAND [args]` to the subcommand's `main`."""

from __future__ import annotations

import importlib
import sys

from ht_service.bench import SUBCOMMANDS


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help") or args[0] not in SUBCOMMANDS:
        names = "|".join(SUBCOMMANDS)
        print(f"usage: python -m ht_service.bench {{{names}}} [--json] [options]", file=sys.stderr)
        if args and args[0] not in ("-h", "--help"):
            print(f"unknown benchmark {args[0]!r}", file=sys.stderr)
            return 2
        return 0 if args else 2
    module = importlib.import_module(SUBCOMMANDS[args[0]])
    return int(module.main(args[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
