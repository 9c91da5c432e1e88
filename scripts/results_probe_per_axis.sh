#!/usr/bin/env bash
# docs/results.md, "The probe's penalty, per target axis": the representation rows probed again since the
# ridge penalty is chosen per target axis, on the paper13 stores (20 demonstrations a task: 16 training and
# 4 held-out episodes) and on 50 fresh demonstrations of the two probe tasks (seeds from 10000, none of
# paper13's: 40 training and 10 held-out episodes).
#
#   bash scripts/results_probe_per_axis.sh     # ~40 min on 2 cores; rerunning skips what is done
#
# Rows: the fresh encoders, main's encoder before the fixes and the PointNet policies, built as
# scripts/results_representation.sh builds them (scripts/representation_rows.sh); GC-MAE: $GCMAE_ENCODER,
# by default the mask-ratio screening's trial at ratio 0.2, seed 0, once COMPLETE (the CPU preset at mask ratio 0.2, bf16;
# scripts/results_ablations.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
DATA50=${DATA50_DIR:-runs/data/probe50}
OUT=${OUT_DIR:-docs/results/representation/per-axis}
PROBE_TASKS=shelf-place,hand-insert
# shellcheck source=scripts/representation_rows.sh
source scripts/representation_rows.sh
GCMAE_ENCODER=${GCMAE_ENCODER:-$(screening_encoder mask_ratio-cpu-screen mask_ratio 0.2 0)}
[ -f "$GCMAE_ENCODER" ] || { echo "GCMAE_ENCODER: $GCMAE_ENCODER is missing" >&2; exit 2; }

log "collect: $DATA (20 a task) and $DATA50 (50 of each probe task)"
"${CLI[@]}" collect --tasks paper13 --episodes 20 --out "$DATA" --seed 0 --no-rgb --workers 2 --no-progress
"${CLI[@]}" collect --tasks "$PROBE_TASKS" --episodes 50 --out "$DATA50" --seed 10000 --no-rgb --workers 2 --no-progress

for variant in $FRESH_VARIANTS; do fresh_encoder "$variant"; done
before_encoder
for task in ${PROBE_TASKS//,/ }; do pointnet "$task"; done

probe_all() {  # probe_all ROWS...: each row's probe on the stores of $DATA into $OUT
  local row
  for row in "$@"; do
    case $row in
      fresh-*) probe_fresh "${row#fresh-}" ;;
      before) probe_before ;;
      gcmae-mask0.2-bf16) probe "$row" "$GCMAE_ENCODER" ;;
      pointnet) for task in ${PROBE_TASKS//,/ }; do probe_pointnet "$task"; done ;;
    esac
  done
}
probe_all before fresh-outside-axis fresh-consistent-axis fresh-consistent-oriented gcmae-mask0.2-bf16 pointnet
DATA=$DATA50 OUT=$OUT/probe50 probe_all fresh-consistent-oriented gcmae-mask0.2-bf16 pointnet
log "done: $PYTHON scripts/results_probe_table.py $OUT (and $OUT/probe50)"
