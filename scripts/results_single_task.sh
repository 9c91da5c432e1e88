#!/usr/bin/env bash
# The single-task table of docs/results.md: Lift3D-VLA-dagger (GC-MAE encoder, frozen, LoRA r = 2) beside
# the PointNet baseline, both with configs/policy/mlp-cpu.yaml on the same 20 demonstrations per task.
#
#   bash scripts/results_single_task.sh        # RESULTS_DIR=runs/results RESULTS_TASKS=a,b,c RESULTS_ROWS=... to change
#
# Rows: lift3d (the head reads the encoder's CLS token, as in the paper), pointnet, and lift3d-mean (the
# same encoder, the head reads the mean of its point tokens: --model.init_args.pooling mean).
#
# 1. collect 20 demonstrations per task; 2. one GC-MAE pretraining on all of them (configs/gcmae/cpu.yaml);
# 3. per task and encoder: fit with rollouts on evaluation seed 0 (10 episodes at epochs 5 and 10; the
# best checkpoint is kept), then 25 rollouts of that checkpoint on evaluation seed 1, which no checkpoint
# choice has seen; 4. the markdown table (scripts/results_table.py). Rerunning skips what is done.
set -euo pipefail
cd "$(dirname "$0")/.."
R=${RESULTS_DIR:-runs/results}
PYTHON=${PYTHON:-.venv/bin/python}
TASKS=${RESULTS_TASKS:-hand-insert,shelf-place,push-wall,button-press,drawer-open,reach}  # hard tasks first
ROWS=${RESULTS_ROWS:-lift3d,pointnet,lift3d-mean}
ENCODER="$R/runs/gcmae-cpu/all/checkpoints/encoder.pt"
row_model() {  # sets `model`: the fit arguments of row $1
  case $1 in
    lift3d) model=(--model.init_args.encoder_path "$ENCODER") ;;
    lift3d-mean) model=(--model.init_args.encoder_path "$ENCODER" --model.init_args.pooling mean) ;;
    pointnet) model=(--model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.PointNetEncoder) ;;
    *) echo "RESULTS_ROWS: unknown row '$1' (allowed: lift3d, lift3d-mean, pointnet)" >&2; exit 2 ;;
  esac
}
for row in ${ROWS//,/ }; do row_model "$row"; done  # before any long work
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }

log "collect 20 demonstrations of $TASKS"
"${CLI[@]}" collect --tasks "$TASKS" --episodes 20 --out "$R/data" --seed 0 --workers 2 --no-progress

if [ ! -f "$R/runs/gcmae-cpu/all/done" ]; then
  log "GC-MAE pretraining on all tasks"
  "${CLI[@]}" fit -c configs/gcmae/cpu.yaml --data.init_args.data_dir "$R/data" --data.init_args.tasks "$TASKS" \
    --trainer.logger.init_args.save_dir "$R/runs" --trainer.logger.init_args.version all --ckpt_path last
  touch "$R/runs/gcmae-cpu/all/done"
fi

for task in ${TASKS//,/ }; do
  for row in ${ROWS//,/ }; do
    out="$R/eval/$row-$task.json"
    [ -f "$out" ] && continue
    row_model "$row"
    version="$row-$task"
    log "fit $version"
    "${CLI[@]}" fit -c configs/policy/mlp-cpu.yaml "${model[@]}" --data.init_args.data_dir "$R/data" \
      --data.init_args.tasks "$task" --trainer.logger.init_args.save_dir "$R/runs" \
      --trainer.logger.init_args.version "$version" --trainer.enable_progress_bar false --ckpt_path last
    best=$(ls -t "$R/runs/policy-mlp-cpu/$version/checkpoints"/best-*.ckpt | head -1)
    log "eval $best: 25 rollouts on evaluation seed 1"
    "${CLI[@]}" eval --ckpt "$best" --tasks "$task" --episodes 25 --seeds 1 --workers 2 --out "$out" --no-progress
  done
done

"$PYTHON" scripts/results_table.py "$R/eval" --tasks "$TASKS"
