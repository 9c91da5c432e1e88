#!/usr/bin/env bash
# The multi-task row of docs/results.md: one LayerwiseVLA (configs/policy/vla-cpu.yaml) on the paper13
# demonstrations and the CPU GC-MAE encoder of scripts/results_representation.sh (the single-task table's),
# scored by the paper's multi-task protocol: the final checkpoint, 20 rollouts per task for each of
# evaluation seeds 0, 1, 2. docs/results/vla-multitask.json is the earlier row (the step-150 encoder).
#
#   bash scripts/results_multi_task.sh        # VLA_TASKS=a,b to change; rerunning skips what is done
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
TASKS=${VLA_TASKS:-button-press,drawer-open,reach,hand-insert}
ENCODER=runs/gcmae-cpu/paper13/checkpoints/encoder.pt
VERSION=multitask-paper13
OUT=${VLA_OUT:-docs/results/vla-multitask-paper13.json}
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }
[ -f "$ENCODER" ] || { echo "the stage-1 encoder $ENCODER is missing: run scripts/results_representation.sh first" >&2; exit 2; }

if [ ! -f "$OUT" ]; then
  log "fit the layer-wise VLA on $TASKS"
  "${CLI[@]}" fit -c configs/policy/vla-cpu.yaml --model.init_args.encoder_path "$ENCODER" \
    --data.init_args.data_dir "$DATA" --data.init_args.tasks "$TASKS" \
    --trainer.logger.init_args.version "$VERSION" --trainer.enable_progress_bar false --trainer.plugins null --ckpt_path last  # float32, as the earlier row
  log "eval the final checkpoint: 20 rollouts x 3 seeds per task"
  "${CLI[@]}" eval --ckpt "runs/policy-vla-cpu/$VERSION/checkpoints/last.ckpt" --tasks "$TASKS" --episodes 20 \
    --seeds 0,1,2 --workers 2 --out "$OUT" --no-progress
fi
"$PYTHON" scripts/results_table.py "$OUT" --multi-task
