#!/usr/bin/env bash
# The cpu evidence run on a 2-core machine: every stage group split over two shards (one
# process keeps ~1.2 cores busy), groups in dependency order, the report after the last.
# Resumable: run it again after an interruption. docs/evidence.md.
#
#   bash scripts/evidence-cpu.sh [OUT] [--preset cpu|compact] [--tasks spatula,spoon,zipper]
#                                [--publish docs/results.md]
set -euo pipefail
out="${1:-runs/evidence-cpu}"
shift || true
tasks=()
publish=none
preset=cpu
while [ $# -gt 0 ]; do
  case "$1" in
    --tasks) tasks=(--tasks "$2"); shift 2 ;;
    --preset) preset="$2"; shift 2 ;;
    --publish) publish="$2"; shift 2 ;;
    *) echo "evidence-cpu.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
shards="${HT_EVIDENCE_SHARDS:-2}"
# the plan first (a changed preset is accepted, finished items are kept), then the shards
python3 - "$preset" "$out" "${tasks[@]}" <<'PY'
import sys
from ht_service.evidence.pipeline import Pipeline
from ht_service.evidence.presets import get_preset
tasks = sys.argv[4].split(",") if len(sys.argv) > 4 else None
Pipeline(get_preset(sys.argv[1]), sys.argv[2], tasks=tasks).stage_plan(replan=True)
PY
for group in demos byola,avid train,export eval,brackets,tsne; do
  pids=()
  for ((i = 0; i < shards; i++)); do
    python3 -m ht_service.cli evidence run --preset "$preset" --out "$out" "${tasks[@]}" \
      --stages "$group" --shard "$i/$shards" --publish none &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
done
python3 -m ht_service.cli evidence report "$out" --publish "$publish"
