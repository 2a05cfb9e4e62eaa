#!/usr/bin/env bash
# The serving benchmark on a GPU, in one call (docs/serving.md, "Precision and GPUs"):
#
#   bash scripts/gpu-serve-bench.sh            # in the repository root of a GPU machine
#   OUT=/some/folder bash scripts/gpu-serve-bench.sh
#
# 1. installs the gpu extra (ONNX Runtime's CUDA build, CUDA 12 / cuDNN 9 from NVIDIA's pip
#    packages) in place of the CPU onnxruntime: the two packages install the same `onnxruntime`
#    module, so the CPU one is removed and the GPU one reinstalled alone;
# 2. checks that ONNX Runtime really starts the CUDA provider on the paper-size bundle;
# 3. times each encoder call fp32 / fp16 on the GPU against fp32 on the CPU, side by side
#    (python -m ht_service.bench precision --device cuda);
# 4. runs `python -m ht_service.bench serve --parts d` with HT_DEVICE=cuda for robot counts
#    GPU_BENCH_ROBOTS (default 1,2,4,8,16), fp32 and fp16 bundles, batching off/on, sampling
#    the GPU's memory with nvidia-smi all along;
# 5. writes everything as JSON to $OUT (a temporary folder if unset) and prints the summary:
#    robots served at p99 <= 0.5 of the 66.7 ms budget, the server's per-chunk cost, peak memory.
#
# Sized for < 8 minutes on a machine with a PyPI mirror or internet (the installs are most of it;
# PIP_FIND_LINKS / PIP_NO_INDEX point pip at a wheelhouse on a machine without one). Needs
# Python >= 3.10 and, if ht_service._native is not built yet, a Rust toolchain (maturin).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-$(mktemp -d -t ht-gpu-bench-XXXXXX)}"
mkdir -p "$OUT"
ROBOTS="${GPU_BENCH_ROBOTS:-1,2,4,8,16}"
DURATION="${GPU_BENCH_DURATION:-6}"
PY="${PYTHON:-python3}"
log() { echo "[gpu-serve-bench $(date -u +%H:%M:%S)] $*" >&2; }

command -v nvidia-smi >/dev/null || { log "nvidia-smi not found: this is not a GPU machine"; exit 2; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"

t0=$(date +%s)
log "installing the gpu extra (and train, for the bench's random-weight export)"
if "$PY" -c "import ht_service._native, torch, onnx" 2>/dev/null; then
  log "hearing-touch and its train extra are installed already: only the GPU build changes"
else
  "$PY" -m pip install --quiet -e '.[gpu,train]'
fi
"$PY" -m pip uninstall --quiet -y onnxruntime onnxruntime-gpu
"$PY" -m pip install --quiet 'onnxruntime-gpu[cuda,cudnn]>=1.20'
log "installed in $(( $(date +%s) - t0 )) s"

"$PY" - <<'EOF' | tee "$OUT/providers.json"
import json
import onnxruntime as ort
ort.preload_dlls()
print(json.dumps({"onnxruntime": ort.__version__, "providers": ort.get_available_providers()}))
assert "CUDAExecutionProvider" in ort.get_available_providers(), "no CUDA provider"
EOF

nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv,noheader,nounits \
  -lms 500 > "$OUT/nvidia-smi.csv" &
SMI=$!
trap 'kill "$SMI" 2>/dev/null || true' EXIT

CACHE="$OUT/cache"
log "precision bench (per encoder call, CPU fp32 vs GPU fp32 / fp16)"
timeout 180 "$PY" -m ht_service.bench precision --json --device cuda --cache "$CACHE" \
  > "$OUT/precision.json" || log "precision bench failed (rc $?); continuing"

log "serving bench on cuda: robots $ROBOTS, $DURATION s each, fp32 and fp16, batching off/on"
HT_DEVICE=cuda HT_KEEP_WARM=off timeout 240 "$PY" -m ht_service.bench serve --json --parts d \
  --robots "$ROBOTS" --duration "$DURATION" --precision float,fp16 --batching off,on \
  --cache "$CACHE" > "$OUT/serve.json" \
  || { log "--precision float,fp16 failed; rerunning with the float bundle only";
       HT_DEVICE=cuda HT_KEEP_WARM=off timeout 240 "$PY" -m ht_service.bench serve --json \
         --parts d --robots "$ROBOTS" --duration "$DURATION" --batching off,on \
         --cache "$CACHE" > "$OUT/serve.json"; }
kill "$SMI" 2>/dev/null || true

"$PY" - "$OUT" <<'EOF' | tee "$OUT/summary.json"
import csv, json, sys
from pathlib import Path

out = Path(sys.argv[1])
serve = json.loads((out / "serve.json").read_text())
d = serve.get("d") or serve.get("d_capacity") or next(
    (v for v in serve.values() if isinstance(v, dict) and "results" in v), {}
)
budget = float(d.get("budget_ms", 2 / 30 * 1e3))
summary = {"budget_ms": budget, "settings": {}}
for name, by_n in (d.get("results") or {}).items():
    rows = {int(n): r for n, r in by_n.items()}
    ok = [n for n, r in rows.items()
          if r["p99_ms"] <= 0.5 * budget and r["chunks"] >= 0.95 * max(1, r["chunks_expected"])]
    summary["settings"][name] = {
        "robots_at_p99_le_half_budget": max(ok, default=0),
        "p99_ms": {n: r["p99_ms"] for n, r in sorted(rows.items())},
        "server_per_chunk_ms": {n: r.get("server_timings_median_ms") for n, r in sorted(rows.items())},
    }
mem = []
with open(out / "nvidia-smi.csv") as f:
    for row in csv.reader(f):
        try:
            mem.append(float(row[1]))
        except (IndexError, ValueError):
            pass
summary["gpu_memory_used_mib"] = {"peak": max(mem, default=None), "samples": len(mem)}
summary["gpu"] = (out / "gpu.txt").read_text().strip()
print(json.dumps(summary, indent=2))
EOF
log "done in $(( $(date +%s) - t0 )) s; JSON in $OUT"
