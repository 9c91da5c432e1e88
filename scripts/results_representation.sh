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
for set in ${SETS//,/ }; do
  case $set in lora|lift3d|all) ;; *) echo "SETS: unknown trainable set '$set' (allowed: lora, lift3d, all)" >&2; exit 2 ;; esac
done
mkdir -p "$OUT"
# shellcheck source=scripts/representation_rows.sh
source scripts/representation_rows.sh

log "collect 20 demonstrations of the 13 paper tasks into $DATA"
"${CLI[@]}" collect --tasks paper13 --episodes 20 --out "$DATA" --seed 0 --no-rgb --workers 2 --no-progress

gcmae paper13
ENCODER=runs/gcmae-cpu/paper13/checkpoints/encoder.pt
"$PYTHON" scripts/results_curves.py runs/gcmae-cpu/paper13 --out "$OUT/gcmae-curves" > "$OUT/gcmae-curves.md"
probe gcmae "$ENCODER"

# Fresh (unpretrained) encoders, one per positional fix: what lifting alone gives the features.
for variant in $FRESH_VARIANTS; do
  fresh_encoder "$variant"
  probe_fresh "$variant"
done

for task in ${PROBE_TASKS//,/ }; do
  pointnet "$task"
  probe_pointnet "$task"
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

before_encoder
probe_before

# 6. The decoders add positions to the mask queries only (decoder_positions: queries), so the encoder's
# own tokens must say where they are (the dynamic branch has no queries): the preset's budget otherwise.
gcmae paper13-queries --model.init_args.decoder_positions queries
probe gcmae-queries runs/gcmae-cpu/paper13-queries/checkpoints/encoder.pt
log "done: $OUT"
