#!/usr/bin/env bash
# The paper-size evidence run on a GPU machine (docs/evidence.md, "The paper preset on a GPU"):
#
#   bash scripts/gpu-evidence.sh               # probe: time every part of the paper preset
#   FULL=1 bash scripts/gpu-evidence.sh        # then the full paper preset (many hours)
#   ENCODERS=encoders.safetensors FULL=1 ...   # with converted AudioSet AVID + R3M weights
#
# 1. installs the train and sim extras (torch with CUDA from PyPI, MuJoCo, franky-sim);
# 2. renders with MUJOCO_GL=egl (the GPU's OpenGL; osmesa is the CPU fallback);
# 3. runs the `paper_probe` preset (the paper network, recipe and 480 x 640 renders at the
#    smallest counts: 2 demonstrations per task, one epoch of each training, one rollout per
#    cell) into $OUT/probe, then `ht evidence estimate $OUT/probe --preset paper` prints what the
#    full paper preset would take on this machine, stage by stage;
# 4. with FULL=1, runs the paper preset into $OUT/paper (resumable: run it again after an
#    interruption) and writes its report.
#
# The probe is sized for a short device call (about 8 minutes on one GPU once installed; not
# yet measured: no GPU was lent to this project when it was written). Training and pretraining
# use the GPU (`--device` defaults to cuda when torch sees one); the simulator and the policy
# server's ONNX Runtime stay on the CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/gpu-evidence}"
PY="${PYTHON:-python3}"
mkdir -p "$OUT"
log() { echo "[gpu-evidence $(date -u +%H:%M:%S)] $*" >&2; }

command -v nvidia-smi >/dev/null || { log "nvidia-smi not found: this is not a GPU machine"; exit 2; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
if ! "$PY" -c "import ht_service._native, torch, mujoco, franky_sim" 2>/dev/null; then
  log "installing the train and sim extras"
  "$PY" -m pip install --quiet -e '.[train,sim]'
fi
"$PY" -c "import torch; assert torch.cuda.is_available(), 'torch sees no GPU'; print(torch.cuda.get_device_name())"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
enc=()
[ -n "${ENCODERS:-}" ] && enc=(--encoders "$ENCODERS")

t0=$(date +%s)
log "probe: the paper preset's parts at the smallest counts"
"$PY" -m ht_service.cli evidence run --preset paper_probe --out "$OUT/probe" "${enc[@]}" \
  --publish none --replan | tee "$OUT/probe.json"
log "probe took $(( $(date +%s) - t0 )) s"
"$PY" -m ht_service.cli evidence estimate "$OUT/probe" --preset paper \
  $([ -n "${ENCODERS:-}" ] && echo --avid) --json | tee "$OUT/estimate-paper.json"

if [ "${FULL:-0}" = "1" ]; then
  log "the paper preset (resumable)"
  "$PY" -m ht_service.cli evidence run --preset paper --out "$OUT/paper" "${enc[@]}" \
    --publish none
  log "report: $OUT/paper/report/results.md"
fi
