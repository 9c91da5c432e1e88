#!/usr/bin/env bash
# The ablations of issue #19 on their full grids with 3 seeds, CPU presets, resumable (each `lift3dvla
# sweep` resumes its study; rerun this script after an interruption):
#   0. the paper13 stores (20 demonstrations a task, no RGB) into runs/data/paper13 unless DATA_DIR names others;
#   1. screening of mask_ratio, decoder_depth and components: CPU-preset GC-MAE on the paper13 stores,
#      scored by the feature probe (one GC-MAE fit a trial, ~25 min in bf16 on 2 cores; 45 trials);
#   2. their confirmations: the screening's best point, the paper's and the grid's ends, each pretrained,
#      fine-tuned on CONFIRM_TASK (default shelf-place: the table's hard task, neither 0% nor 100%) and
#      scored by 50 rollouts on evaluation seed 1, per seed; the fine-tuning reads 20 demonstrations of
#      CONFIRM_TASK collected with RGB into runs/data/confirm-rgb (the components' RGB baseline needs
#      images; the paper13 stores have none), the same seeds as paper13's;
#   3. layers x stride: the 16-layer CPU VLA on VLA_TASKS with one stage-1 encoder, $ENCODER: by default the
#      mask-ratio screening's COMPLETE trial at 0.6, seed 0 (the CPU preset's own mask ratio and seed), pretrained
#      again from the trial's recorded command when this machine lacks its runs/ (resumable; the rebuilt probe
#      score is printed beside the recorded one: bf16 and float32 CPUs give close, not equal, numbers).
# The studies live in runs/sweeps/optuna.db; a snapshot of it, $RESULTS_OUT/optuna.db (SQLite's online backup,
# taken after each study and whenever `SNAPSHOT_ONLY=1 bash scripts/results_ablations.sh` runs beside a sweep, which
# also writes every study's report so far),
# is committed with the CSVs, and a machine without runs/sweeps/optuna.db starts from it: finished trials are
# kept across machines, a trial cut off goes stale and runs again.
# After each study its sweep-report CSV goes to $RESULTS_OUT/<study>.csv and its printed report (intervals and the
# computed ordering statements) to <study>.txt, the same in Markdown to <study>.md (commit them as they grow); at the end
# notebooks/ablations.ipynb runs headless and writes its PNGs (each study beside the paper's numbers) to
# $FIGURES_OUT (default docs/results/figures), which docs/results.md links.
#
#   bash scripts/results_ablations.sh                     # everything, in that order
#   LEVELS=screening bash scripts/results_ablations.sh    # the screenings only
#   SEEDS=0 LEVELS=screening bash scripts/results_ablations.sh  # seed 0 of every point first: each grid's
#                                         # shape hours sooner; SEEDS=1,2 later fills in the rest
#   ABLATIONS="components decoder_depth" bash scripts/results_ablations.sh  # some grids, in this order
#   ABLATIONS=layers_stride POINTS=2x4 LEVELS=confirmation bash scripts/results_ablations.sh  # step 3 alone
#   ABLATIONS=decoder_depth POINTS=16 SEEDS=0 LEVELS=screening bash scripts/results_ablations.sh  # one cell
#   DRY_RUN=1 bash scripts/results_ablations.sh           # check every study and print its trials
#   WORKERS=2 bash scripts/results_ablations.sh           # two trials at once, one core each: 1.36x the
#                                         # samples/s of one on 2 cores (benchmarks/sweep_workers.py)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
TASK=${CONFIRM_TASK:-shelf-place}
VLA_TASKS=${VLA_TASKS:-button-press,drawer-open,reach,hand-insert}
OUT=${RESULTS_OUT:-docs/results/ablations}
FIGURES=${FIGURES_OUT:-docs/results/figures}
LEVELS=${LEVELS:-screening,confirmation}
LEVEL_LIST=${LEVELS//,/ }
GCMAE_ABLATIONS="mask_ratio decoder_depth components"  # the two-level GC-MAE grids, in their default order
ALL_ABLATIONS="$GCMAE_ABLATIONS layers_stride"  # layers_stride: one level, rollouts; it runs with LEVELS' confirmation
ABLATIONS=${ABLATIONS:-$ALL_ABLATIONS}
has() { [[ " $2 " == *" $1 "* ]]; }  # has WORD LIST
for ablation in $ABLATIONS; do  # before any work
  has "$ablation" "$ALL_ABLATIONS" || { echo "ABLATIONS: '$ablation' is not one of $ALL_ABLATIONS" >&2; exit 2; }
done
for level in $LEVEL_LIST; do
  has "$level" "screening confirmation" || { echo "LEVELS: '$level' is not one of screening, confirmation" >&2; exit 2; }
done
CONFIRM_GCMAE=""  # the GC-MAE grids whose confirmation runs: they fine-tune on the RGB stores
if has confirmation "$LEVEL_LIST"; then
  for ablation in $ABLATIONS; do has "$ablation" "$GCMAE_ABLATIONS" && CONFIRM_GCMAE+=" $ablation"; done
fi
SWEEP=("$PYTHON" -m lift3dvla.cli sweep --runs-dir runs/sweeps --workers "${WORKERS:-1}" ${DRY_RUN:+--dry-run} ${SEEDS:+--seeds "$SEEDS"}
       ${POINTS:+--points "$POINTS"})
REPORT=("$PYTHON" -m lift3dvla.cli sweep-report --storage sqlite:///runs/sweeps/optuna.db)
QUIET=(--set pretrain.trainer.enable_progress_bar=false)
RGB_DATA=runs/data/confirm-rgb
FINETUNE=(--set finetune.data.init_args.data_dir="$RGB_DATA" --set finetune.data.init_args.tasks="$TASK"
          --set finetune.trainer.enable_progress_bar=false)
STORAGE_FILE=runs/sweeps/optuna.db
SNAPSHOT=$OUT/optuna.db
# shellcheck source=scripts/representation_rows.sh
source scripts/representation_rows.sh  # log, screening_encoder
snapshot() {  # the storage as it is now into $SNAPSHOT (consistent while a sweep writes), unless a dry run
  [ -n "${DRY_RUN:-}" ] || [ ! -f "$STORAGE_FILE" ] && return
  mkdir -p "$OUT"
  "$PYTHON" -c 'import sqlite3, sys
source, target = sqlite3.connect(sys.argv[1]), sqlite3.connect(sys.argv[2])
source.backup(target)
target.execute("VACUUM")
target.close()
source.close()' "$STORAGE_FILE" "$SNAPSHOT"
}
report() {  # report STUDY: its CSV and the printed report (intervals, ordering statements), unless a dry run
  [ -n "${DRY_RUN:-}" ] && return
  mkdir -p "$OUT"
  "${REPORT[@]}" "$1" --out "$OUT/$1.csv" --markdown "$OUT/$1.md" | tee "$OUT/$1.txt"
  snapshot
}
mkdir -p runs/sweeps
if [ -n "${SNAPSHOT_ONLY:-}" ]; then  # beside a running sweep: every study's report so far, then the snapshot
  [ -f "$STORAGE_FILE" ] || { echo "no $STORAGE_FILE to report or snapshot" >&2; exit 2; }
  for study in $("$PYTHON" -c 'import optuna, sys
print(" ".join(s.study_name for s in optuna.get_all_study_summaries(sys.argv[1])))' "sqlite:///$STORAGE_FILE"); do
    report "$study"  # each report ends with a snapshot
  done
  exit 0
fi
if [ ! -f "$STORAGE_FILE" ] && [ -f "$SNAPSHOT" ]; then
  log "no $STORAGE_FILE: starting from the committed snapshot $SNAPSHOT"
  cp "$SNAPSHOT" "$STORAGE_FILE"
fi

if [ -z "${DATA_DIR:-}" ]; then  # the default stores: collected here (resumable; done: nothing to do)
  log "collect 20 demonstrations of each paper13 task, without RGB, into $DATA"
  [ -n "${DRY_RUN:-}" ] || "$PYTHON" -m lift3dvla.cli collect --tasks paper13 --episodes 20 --out "$DATA" --seed 0 \
    --no-rgb --workers 2 --no-progress
fi
if [ -n "$CONFIRM_GCMAE" ]; then
  log "collect 20 $TASK demonstrations with RGB into $RGB_DATA (done: nothing to do)"
  [ -n "${DRY_RUN:-}" ] || "$PYTHON" -m lift3dvla.cli collect --tasks "$TASK" --episodes 20 --out "$RGB_DATA" --seed 0 --no-progress
fi
for level in $LEVEL_LIST; do
  for ablation in $ABLATIONS; do
    has "$ablation" "$GCMAE_ABLATIONS" || continue
    log "$ablation: $level"
    if [ "$level" = screening ]; then
      "${SWEEP[@]}" "sweeps/$ablation.yaml" --level screening --set pretrain.data.init_args.data_dir="$DATA" "${QUIET[@]}"
      report "$ablation-cpu-screen"
    else
      "${SWEEP[@]}" "sweeps/$ablation.yaml" --level confirmation --set pretrain.data.init_args.data_dir="$DATA" "${QUIET[@]}" "${FINETUNE[@]}"
      report "$ablation-cpu-confirm"
    fi
  done
done

if has confirmation "$LEVEL_LIST" && has layers_stride "$ABLATIONS"; then
  log "layers_stride"
  ENCODER=${ENCODER:-$(screening_encoder mask_ratio-cpu-screen mask_ratio 0.6 0)}
  if [ -n "${DRY_RUN:-}" ] && [ ! -f "$ENCODER" ]; then
    log "layers_stride: not checked by this dry run, its ENCODER is not built yet"; exit 0
  fi
  [ -f "$ENCODER" ] || { echo "ENCODER: the stage-1 encoder $ENCODER is missing" >&2; exit 2; }
  "${SWEEP[@]}" sweeps/layers_stride.yaml --set finetune.model.init_args.encoder_path="$ENCODER" \
    --set finetune.data.init_args.data_dir="$DATA" --set finetune.data.init_args.tasks="$VLA_TASKS" \
    --set finetune.trainer.enable_progress_bar=false
  report layers_stride-cpu
fi

[ -n "${DRY_RUN:-}" ] && exit 0
log "figures: notebooks/ablations.ipynb -> $FIGURES"
LIFT3DVLA_FIGURES_DIR="$(realpath -m "$FIGURES")" MPLBACKEND=Agg "$PYTHON" -c '
import nbformat, nbclient
notebook = nbformat.read("notebooks/ablations.ipynb", as_version=4)
nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": "notebooks"}}).execute()'
