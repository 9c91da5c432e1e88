#!/usr/bin/env bash
# The sweep tables of docs/results.md: the mask-ratio and layers x stride ablations with the CPU preset
# at a reduced budget (two points, one seed each), on the single-task script's stores and encoder.
#
#   bash scripts/results_sweeps.sh        # after scripts/results_single_task.sh; rerunning resumes
#   DRY_RUN=1 bash scripts/results_sweeps.sh   # check and print the trials only
#
# Mask ratio: GC-MAE on all six tasks for 150 steps at each ratio (the preset: 400; the single-task
# table's encoder also stopped at 150), then the MLP policy on button-press for 5 epochs (the preset:
# 10), then 10 rollouts on evaluation seed 1. Ratios 0.2 and 0.6; add more with MASK_POINTS=0.2,0.6,0.9
# (the same study: finished points are skipped). The points are given by hand at the confirmation level
# of the two-level file (no screening first): study mask_ratio-cpu-small-confirm (docs/results.md's
# table ran as mask_ratio-cpu-small, before the file had two levels).
# Layers x stride: the 16-layer CPU VLA on button-press and reach for one epoch, then 10 rollouts per
# task on seed 1. Points 1x1 and 4x4, the paper's two ends (LS_POINTS=1x1,2x2,4x4 adds more).
set -euo pipefail
cd "$(dirname "$0")/.."
R=${RESULTS_DIR:-runs/results}
PYTHON=${PYTHON:-.venv/bin/python}
MASK_TASK=${MASK_TASK:-button-press}
VLA_TASKS=${VLA_TASKS:-button-press,reach}
MASK_POINTS=${MASK_POINTS:-0.2,0.6}
LS_POINTS=${LS_POINTS:-1x1,4x4}
ALL_TASKS=hand-insert,shelf-place,push-wall,button-press,drawer-open,reach
SWEEP=("$PYTHON" -m lift3dvla.cli sweep --runs-dir "$R/sweeps")
REPORT=("$PYTHON" -m lift3dvla.cli sweep-report --storage "sqlite:///$R/sweeps/optuna.db")

"${SWEEP[@]}" sweeps/mask_ratio.yaml ${DRY_RUN:+--dry-run} --level confirmation --study mask_ratio-cpu-small \
  --points "$MASK_POINTS" --seeds 0 --set evaluate.episodes=10 \
  --set pretrain.data.init_args.data_dir="$R/data" --set pretrain.data.init_args.tasks="$ALL_TASKS" \
  --set pretrain.trainer.max_steps=150 \
  --set finetune.data.init_args.data_dir="$R/data" --set finetune.data.init_args.tasks="$MASK_TASK" \
  --set finetune.trainer.max_epochs=5 --set finetune.trainer.enable_progress_bar=false
[ -n "${DRY_RUN:-}" ] || "${REPORT[@]}" mask_ratio-cpu-small-confirm --out "$R/sweeps/mask_ratio-cpu-small-confirm.csv"

"${SWEEP[@]}" sweeps/layers_stride.yaml ${DRY_RUN:+--dry-run} --study layers_stride-cpu-small --points "$LS_POINTS" --seeds 0 \
  --set finetune.model.init_args.encoder_path="$R/runs/gcmae-cpu/all/checkpoints/encoder.pt" \
  --set finetune.data.init_args.data_dir="$R/data" --set finetune.data.init_args.tasks="$VLA_TASKS" \
  --set finetune.trainer.enable_progress_bar=false
[ -n "${DRY_RUN:-}" ] || "${REPORT[@]}" layers_stride-cpu-small --out "$R/sweeps/layers_stride-cpu-small.csv"
