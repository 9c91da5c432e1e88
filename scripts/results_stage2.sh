#!/usr/bin/env bash
# Stage-2 settings (pooling, trainable set, lr schedule, weight averaging) on one hard task, chosen from
# validation curves and from rollouts on evaluation seeds 3 and 4, which the single-task table never scores
# (docs/results.md, "Stage 2"). The fits are those of scripts/results_single_task.sh (same data, encoder,
# budget and rows), named stage2-<row>-<task>[-s<seed>]; eval files and validation curves
# (stage2-val-curves.csv) go to docs/results/stage2/.
#
#   bash scripts/results_stage2.sh        # STAGE2_TASK=shelf-place STAGE2_ROWS=pointnet,all-mean_max+ema STAGE2_SEEDS=0
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${STAGE2_TASK:-shelf-place}
# The rows of docs/results.md's "Stage-2 budget" (three fits each). Rows without a modifier take the preset's
# schedule (cosine since then); the "Stage 2: pooling" rows before it were fitted at constant lr (their runs
# and files: stage2-<row>-<task>, docs/results/representation/).
ROWS=${STAGE2_ROWS:-pointnet+constant,pointnet+cosine,all-mean_max+cosine}
SEEDS=${STAGE2_SEEDS:-0,1,2}
RESULTS_TASKS=$TASK RESULTS_ROWS=$ROWS RESULTS_SEEDS=$SEEDS RESULTS_EVAL_SEEDS=3,4 RESULTS_OUT=docs/results/stage2 \
  RESULTS_PREFIX=${RESULTS_PREFIX:-stage2-} bash scripts/results_single_task.sh
