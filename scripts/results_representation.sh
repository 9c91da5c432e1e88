#!/usr/bin/env bash
# The "Representation" section of docs/results.md: feature probes of the lifted encoder before and after
# the lifting / GC-MAE fixes beside PointNet, and the stage-2 trainable sets on one hard task.
#
#   bash scripts/results_representation.sh     # PROBE_TASKS=shelf-place,hand-insert SETS_TASK=shelf-place to change
#
# 1. collect 20 demonstrations of the paper's 13 tasks (no images: GC-MAE and the probe read clouds);
# 2. GC-MAE with configs/gcmae/cpu.yaml (the "after" encoder), and with main's settings before this
#    section's fixes (mirrored faces, MAE's grid, frame_gap 1, direct dynamic forecast, 150 steps on
#    button-press: the "before" encoder); 3. PointNet policies (configs/policy/mlp-cpu.yaml) on the probe
#    tasks; 4. probes of every encoder (docs/results/representation/probe-<row>.json); 5. the single-task
#    policy on SETS_TASK with encoder_trainable lora, lift3d and all, each scored by 50 rollouts
#    (25 on each of evaluation seeds 1 and 2; the fit's checkpoint choice saw only seed 0); 6. GC-MAE with
#    decoder_positions: queries (runs/gcmae-cpu/paper13-queries) and its probe (row gcmae-queries).
# Rerunning skips what is done; every fit resumes from its last.ckpt.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
OUT=${OUT_DIR:-docs/results/representation}
PROBE_TASKS=${PROBE_TASKS:-shelf-place,hand-insert}
SETS_TASK=${SETS_TASK:-shelf-place}
SETS=${SETS:-lora,lift3d,all}
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }
for set in ${SETS//,/ }; do
  case $set in lora|lift3d|all) ;; *) echo "SETS: unknown trainable set '$set' (allowed: lora, lift3d, all)" >&2; exit 2 ;; esac
done
mkdir -p "$OUT"

log "collect 20 demonstrations of the 13 paper tasks into $DATA"
"${CLI[@]}" collect --tasks paper13 --episodes 20 --out "$DATA" --seed 0 --no-rgb --workers 2 --no-progress

gcmae() {  # gcmae VERSION [overrides...]: one resumable GC-MAE fit into runs/gcmae-cpu/VERSION
  local version=$1; shift
  if [ ! -f "runs/gcmae-cpu/$version/done" ]; then
    log "GC-MAE $version"
    "${CLI[@]}" fit -c configs/gcmae/cpu.yaml --data.init_args.data_dir "$DATA" --trainer.logger.init_args.version "$version" \
      --trainer.enable_progress_bar false --trainer.plugins null "$@" --ckpt_path last  # float32, as recorded
    touch "runs/gcmae-cpu/$version/done"
  fi
}
probe() {  # probe ROW ENCODER [tasks]
  local json="$OUT/probe-$1.json"
  [ -f "$json" ] && return
  log "probe $1"
  "${CLI[@]}" probe --encoder "$2" --data-dir "$DATA" --tasks "${3:-$PROBE_TASKS}" --out "$json"
}
# This section's policies keep the preset's settings of its time: CLS (or PointNet's max) pooling and a
# constant learning rate (the preset has since moved to mean_max, all and cosine: "Stage-2 budget").
policy() {  # policy VERSION TASK [overrides...]: a resumable mlp-cpu fit into runs/policy-mlp-cpu/VERSION
  local version=$1 task=$2; shift 2
  if [ ! -f "runs/policy-mlp-cpu/$version/done" ]; then
    log "fit policy $version"
    "${CLI[@]}" fit -c configs/policy/mlp-cpu.yaml --data.init_args.data_dir "$DATA" --data.init_args.tasks "$task" \
      --model.init_args.pooling encoder --model.init_args.lr_schedule constant \
      --trainer.logger.init_args.version "$version" --trainer.enable_progress_bar false --trainer.plugins null "$@" --ckpt_path last
    touch "runs/policy-mlp-cpu/$version/done"
  fi
}

gcmae paper13
ENCODER=runs/gcmae-cpu/paper13/checkpoints/encoder.pt
"$PYTHON" scripts/results_curves.py runs/gcmae-cpu/paper13 --out "$OUT/gcmae-curves" > "$OUT/gcmae-curves.md"
probe gcmae "$ENCODER"

# Fresh (unpretrained) encoders, one per positional fix: what lifting alone gives the features.
for variant in outside-axis consistent-axis consistent-oriented; do
  file="runs/fresh-$variant.pt"
  [ -f "$file" ] || "$PYTHON" -c "
import sys, torch
from lift3dvla.models import LiftedPointEncoder
torch.manual_seed(0)
faces, grid = sys.argv[1].split('-')
LiftedPointEncoder(faces=faces, scratch_grid=grid).save_export(sys.argv[2])" "$variant" "$file"
  probe "fresh-$variant" "$file"
done

for task in ${PROBE_TASKS//,/ }; do
  policy "pointnet-$task" "$task" --model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.PointNetEncoder
  probe "pointnet-$task" "runs/policy-mlp-cpu/pointnet-$task/checkpoints/last.ckpt" "$task"
done

for set in ${SETS//,/ }; do
  version="trainable-$set-$SETS_TASK"
  policy "$version" "$SETS_TASK" --model.init_args.encoder_path "$ENCODER" --model.init_args.encoder_trainable "$set"
  json="$OUT/$version.json"
  if [ ! -f "$json" ]; then
    best=$(ls -t "runs/policy-mlp-cpu/$version/checkpoints"/best-*.ckpt | head -1)
    log "eval $best: 25 rollouts on each of evaluation seeds 1 and 2"
    "${CLI[@]}" eval --ckpt "$best" --tasks "$SETS_TASK" --episodes 25 --seeds 1,2 --workers 2 --out "$json" --no-progress
  fi
done

# main's encoder before this section's fixes, as docs/results.md's single-task table had it (the CPU
# preset's settings then, stopped at step 150; frame_gap 1; one task here, button-press, the quickstart's).
gcmae before --data.init_args.tasks button-press --data.init_args.frame_gap 1 --trainer.max_steps 150 \
  --trainer.val_check_interval 50 --model.init_args.dynamic_residual false \
  --model.init_args.encoder.init_args.faces outside --model.init_args.encoder.init_args.scratch_grid axis
probe before runs/gcmae-cpu/before/checkpoints/encoder.pt

# 6. The decoders add positions to the mask queries only (decoder_positions: queries), so the encoder's
# own tokens must say where they are (the dynamic branch has no queries): the preset's budget otherwise.
gcmae paper13-queries --model.init_args.decoder_positions queries
probe gcmae-queries runs/gcmae-cpu/paper13-queries/checkpoints/encoder.pt
log "done: $OUT"
