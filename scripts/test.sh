#!/usr/bin/env bash
# Installs everything the tests need, then runs all of them: Rust and Python, linters included.
# This is the README's test command; .ci/run calls it.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-system-deps.sh
python3 -m pip install --quiet --upgrade pip
python3 -m pip install --quiet -e '.[test]'

echo "== cargo fmt --check";   cargo fmt --all -- --check
echo "== cargo clippy";        cargo clippy --workspace --all-targets -- -D warnings
echo "== cargo test";          cargo test --workspace
echo "== ruff check";          ruff check .
echo "== ruff format --check"; ruff format --check .
echo "== pytest";              python3 -m pytest tests "$@"
