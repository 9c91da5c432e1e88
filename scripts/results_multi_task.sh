#!/usr/bin/env bash
# The multi-task rows of docs/results.md: one LayerwiseVLA (configs/policy/vla-cpu.yaml) on the stores and
# the GC-MAE encoder of scripts/results_single_task.sh, scored by the multi-task protocol: the final
# checkpoint, 20 rollouts per task for each of evaluation seeds 0, 1, 2.
#
#   bash scripts/results_multi_task.sh        # after results_single_task.sh; RESULTS_DIR, VLA_TASKS to change
set -euo pipefail
cd "$(dirname "$0")/.."
R=${RESULTS_DIR:-runs/results}
PYTHON=${PYTHON:-.venv/bin/python}
TASKS=${VLA_TASKS:-button-press,drawer-open,reach,hand-insert}
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }
ENCODER="$R/runs/gcmae-cpu/all/checkpoints/encoder.pt"
OUT="$R/eval/vla-multitask.json"

if [ ! -f "$OUT" ]; then
  log "fit the layer-wise VLA on $TASKS"
  "${CLI[@]}" fit -c configs/policy/vla-cpu.yaml --model.init_args.encoder_path "$ENCODER" \
    --data.init_args.data_dir "$R/data" --data.init_args.tasks "$TASKS" --trainer.logger.init_args.save_dir "$R/runs" \
    --trainer.logger.init_args.version multitask --trainer.enable_progress_bar false --ckpt_path last
  log "eval the final checkpoint: 20 rollouts x 3 seeds per task"
  "${CLI[@]}" eval --ckpt "$R/runs/policy-vla-cpu/multitask/checkpoints/last.ckpt" --tasks "$TASKS" --episodes 20 \
    --seeds 0,1,2 --workers 2 --out "$OUT" --no-progress
fi
"$PYTHON" scripts/results_table.py "$OUT" --multi-task
