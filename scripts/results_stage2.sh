#!/usr/bin/env bash
# Stage-2 settings on one hard task, chosen from validation curves (docs/results.md, "Stage 2: pooling
# and trainable set"): each row is a configs/policy/mlp-cpu.yaml fit on the same 20 demonstrations with
# the validation loss after every epoch (configs/policy/val-curves.yaml: no rollouts during the fit),
# then its last checkpoint scored by 50 rollouts (25 on each of evaluation seeds 1 and 2).
#
#   bash scripts/results_stage2.sh        # STAGE2_TASK=shelf-place STAGE2_ROWS=lora-mean,pointnet to change
#
# Needs the paper13 demonstrations and the CPU GC-MAE encoder (scripts/results_representation.sh).
# Rows: <trainable set>-<pooling> on the GC-MAE encoder, scratch-<...> on a fresh lifted encoder
# (g256: 256 groups of 16 points), pointnet. Rerunning skips what is done; fits resume from last.ckpt.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
OUT=${OUT_DIR:-docs/results/representation}
TASK=${STAGE2_TASK:-shelf-place}
ROWS=${STAGE2_ROWS:-lora-mean,lora-mean_max,all-mean_max,scratch-all-mean_max,scratch-all-g256-mean_max,pointnet}
ENCODER=runs/gcmae-cpu/paper13/checkpoints/encoder.pt
FRESH=(--model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.LiftedPointEncoder)
row_args() {  # sets `args`: the fit arguments of row $1
  case $1 in
    lora-mean|lora-mean_max|all-mean_max)
      args=(--model.init_args.encoder_path "$ENCODER" --model.init_args.encoder_trainable "${1%%-*}" --model.init_args.pooling "${1#*-}") ;;
    scratch-all-mean_max) args=("${FRESH[@]}" --model.init_args.pooling mean_max) ;;
    scratch-all-g256-mean_max) args=("${FRESH[@]}" --model.init_args.encoder.init_args.num_groups 256
                                     --model.init_args.encoder.init_args.group_size 16 --model.init_args.pooling mean_max) ;;
    pointnet) args=(--model.init_args.encoder lift3dvla.models.PointNetEncoder) ;;
    *) echo "STAGE2_ROWS: unknown row '$1' (allowed: lora-mean, lora-mean_max, all-mean_max, scratch-all-mean_max, scratch-all-g256-mean_max, pointnet)" >&2; exit 2 ;;
  esac
}
for row in ${ROWS//,/ }; do row_args "$row"; done  # before any long work
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }
mkdir -p "$OUT"

for row in ${ROWS//,/ }; do
  version="stage2-$row-$TASK"
  run="runs/policy-mlp-cpu/$version"
  if [ ! -f "$run/done" ]; then
    row_args "$row"
    log "fit $version"
    "${CLI[@]}" fit -c configs/policy/mlp-cpu.yaml -c configs/policy/val-curves.yaml "${args[@]}" \
      --data.init_args.data_dir "$DATA" --data.init_args.tasks "$TASK" --trainer.logger.init_args.version "$version" \
      --trainer.enable_progress_bar false --ckpt_path last
    touch "$run/done"
  fi
  json="$OUT/$version.json"
  if [ ! -f "$json" ]; then
    log "eval $version: 25 rollouts on each of evaluation seeds 1 and 2"
    "${CLI[@]}" eval --ckpt "$run/checkpoints/last.ckpt" --tasks "$TASK" --episodes 25 --seeds 1,2 --workers 2 --out "$json" --no-progress
  fi
done
runs=()
for row in ${ROWS//,/ }; do runs+=("runs/policy-mlp-cpu/stage2-$row-$TASK"); done
"$PYTHON" scripts/results_val_curves.py "${runs[@]}" --out "$OUT/stage2-val-$TASK.csv"
