"""Benchmarks: `python -m ht_service.bench frontend|serve|precision|contract [--json]`.

Each subcommand lives in its own module and is imported only when chosen, so the frontend
benchmark never imports the service stack (and the reverse)."""

from __future__ import annotations

SUBCOMMANDS = {
    "frontend": "ht_service.bench.frontend",
    "serve": "ht_service.bench.serve",
    "precision": "ht_service.bench.precision",
    "contract": "ht_service.bench.contract",
}
