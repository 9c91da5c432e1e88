#!/usr/bin/env bash
# The single-task table of docs/results.md, under one protocol: for each task, row and training seed, one
# configs/policy/mlp-cpu.yaml fit on the same 20 demonstrations (runs/data/paper13) with the same stage-1
# encoder (runs/gcmae-cpu/paper13, from scripts/results_representation.sh) and the same budget, no rollouts
# during the fit and its last checkpoint kept (configs/policy/val-curves.yaml: validation loss every epoch);
# each kept checkpoint scored by 50 rollouts, 25 on each of evaluation seeds 1 and 2, which no choice of
# checkpoint or setting has seen (stage-2 settings are chosen on seeds 3 and 4: scripts/results_stage2.sh).
#
#   bash scripts/results_single_task.sh        # then: python scripts/results_table.py docs/results/single-task
#   RESULTS_TASKS=shelf-place RESULTS_ROWS=pointnet,lift3d RESULTS_SEEDS=0,1,2 bash scripts/results_single_task.sh
#
# Rows: lift3d (the GC-MAE encoder with the preset's LoRA rank, trainable set and pooling), lift3d-scratch
# (the same architecture fresh, with the same LoRA, trainable set and pooling), pointnet (its own max-pool);
# and for choosing settings, <trainable set>-<pooling> on the GC-MAE encoder (e.g. all-mean_max),
# scratch-<set>[-g256|-o10]-<pooling> (a fresh encoder without LoRA; g256: 256 groups of 16 points; o10:
# offset_scale 10); any row
# may end in +cosine (lr decayed to 0), +constant, +ema (the weights' moving average, decay 0.99, is
# checkpointed), +aug (training clouds moved by up to 3 cm, scaled by up to 5%, jittered by 2 mm: the
# DataModule's augment_*), +shuffle (each training cloud's points in a random order: augment_shuffle), +centre (the
# loaded encoder gains a linear embedding of its token centres: centre_embedding), +abs (its tokenizer reads the points'
# coordinates too: absolute_points), +elr<scale> (the encoder's learning rate times <scale>, e.g. +elr0.1: encoder_lr_scale),
# +kp<count> (the head also reads <count> soft-argmax keypoints of the tokens' positions: keypoints), +kpt<temperature>
# (their softmax's starting temperature: keypoint_temperature), +kpf (each keypoint also carries its softmax's mean
# token: keypoint_features; with all-none, attention pooling), +kpz (their scores start at zero, every keypoint on
# all tokens equally: keypoint_zero_init), +ep<epochs> (the fit's epochs instead of the preset's 10; the cosine
# schedule spans them), +tpn<width> (a PointNet over the tokens and their
# positions, that wide: token_pointnet). Pooling none (all-none): the head reads the keypoints or the token PointNet,
# and the state, only.
# Every other setting is the preset's. DATA_DIR with RESULTS_EPISODES: another set of demonstrations (collected
# from the same seeds, so its first 20 are runs/data/paper13's). RESULTS_SEEDS: training seeds (seed_everything;
# the demonstrations and their split stay fixed). Runs: runs/policy-mlp-cpu/<prefix><row>-<task>[-s<seed>]
# (no suffix for seed 0), eval files $RESULTS_OUT/<same name>.json, their validation curves
# $RESULTS_OUT/<prefix>val-curves.csv. Rerunning skips what is done; fits
# resume from last.ckpt. Fits run in float32 (--trainer.plugins null: the preset's bf16 plugin off), as
# every cell recorded so far did.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DATA=${DATA_DIR:-runs/data/paper13}
EPISODES=${RESULTS_EPISODES:-20}  # demonstrations per task in $DATA (another DATA_DIR for another count)
OUT=${RESULTS_OUT:-docs/results/single-task}
PREFIX=${RESULTS_PREFIX:-table-}
TASKS=${RESULTS_TASKS:-hand-insert,shelf-place,push-wall,button-press,drawer-open,reach}  # hard tasks first
ROWS=${RESULTS_ROWS:-lift3d,lift3d-scratch,pointnet}
SEEDS=${RESULTS_SEEDS:-0}
EVAL_SEEDS=${RESULTS_EVAL_SEEDS:-1,2}
ENCODER=runs/gcmae-cpu/paper13/checkpoints/encoder.pt
PRESET=configs/policy/mlp-cpu.yaml
preset() { "$PYTHON" -c "import yaml; print(yaml.safe_load(open('$PRESET'))['model']['init_args']['$1'])"; }
TRAINABLE=$(preset encoder_trainable) LORA_RANK=$(preset lora_rank)
TASK_NAMES=(hand-insert shelf-place push-wall button-press drawer-open reach)
SELECTION_SEEDS=(3 4)  # seen by scripts/results_stage2.sh; the table's scores must not be

fresh() {  # fresh SET [extra encoder init args]: a fresh lifted encoder with trainable set SET
  args=(--model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.LiftedPointEncoder
        --model.init_args.encoder.init_args.trainable "$1" "${@:2}")
}
MODIFIERS='+cosine, +constant, +ema, +aug, +shuffle, +centre, +abs, +elr<scale>, +kp<count>, +kpt<temperature>, +kpf, +kpz, +ep<epochs>, +tpn<width>'  # the row modifiers row_args takes
row_args() {  # sets `args`: the fit arguments of row $1 (<base>[+<modifier>...])
  local base=${1%%+*} modifiers=${1#"${1%%+*}"} trainable_set pooling
  case $base in
    lift3d) args=(--model.init_args.encoder_path "$ENCODER"); needs_encoder=1 ;;
    lift3d-scratch) fresh "$TRAINABLE" --model.init_args.encoder.init_args.lora_rank "$LORA_RANK" ;;  # LoRA too, as lift3d's
    pointnet) args=(--model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.PointNetEncoder
                    --model.init_args.pooling encoder) ;;  # its own max-pool
    lora-encoder|lora-mean|lora-mean_max|lift3d-mean_max|all-mean|all-mean_max|all-none)
      args=(--model.init_args.encoder_path "$ENCODER" --model.init_args.encoder_trainable "${base%%-*}" --model.init_args.pooling "${base#*-}")
      needs_encoder=1 ;;
    scratch-all-mean_max|scratch-all-none|scratch-all-g256-mean_max|scratch-lora-mean_max|scratch-all-o10-mean_max)
      trainable_set=${base#scratch-}; trainable_set=${trainable_set%%-*}; pooling=${base##*-}
      if [[ $base == *-g256-* ]]; then
        fresh "$trainable_set" --model.init_args.encoder.init_args.num_groups 256 --model.init_args.encoder.init_args.group_size 16
      elif [[ $base == *-o10-* ]]; then
        fresh "$trainable_set" --model.init_args.encoder.init_args.offset_scale 10
      else
        fresh "$trainable_set"
      fi
      args+=(--model.init_args.pooling "$pooling") ;;
    *) echo "RESULTS_ROWS: unknown row '$1' (allowed: lift3d, lift3d-scratch, pointnet, lora-encoder, lora-mean, lora-mean_max, lift3d-mean_max, all-mean, all-mean_max, all-none, scratch-all-mean_max, scratch-all-none, scratch-all-g256-mean_max, scratch-lora-mean_max, scratch-all-o10-mean_max; each may end in $MODIFIERS)" >&2; exit 2 ;;
  esac
  for modifier in ${modifiers//+/ }; do
    case $modifier in
      cosine|constant) args+=(--model.init_args.lr_schedule "$modifier") ;;
      ema) args+=(--trainer.callbacks+=lightning.pytorch.callbacks.EMAWeightAveraging --trainer.callbacks.decay 0.99) ;;
      aug) args+=(--data.init_args.augment_shift 0.03 --data.init_args.augment_scale 0.05 --data.init_args.augment_jitter 0.002) ;;
      shuffle) args+=(--data.init_args.augment_shuffle true) ;;
      centre) args+=(--model.init_args.centre_embedding true) ;;
      abs) args+=(--model.init_args.absolute_points true) ;;
      elr[0-9]*) [[ ${modifier#elr} =~ ^[0-9]*\.?[0-9]+$ ]] || { echo "RESULTS_ROWS: '+$modifier' in '$1': +elr takes a number (e.g. +elr0.1)" >&2; exit 2; }
                 args+=(--model.init_args.encoder_lr_scale "${modifier#elr}") ;;
      kp[0-9]*) [[ ${modifier#kp} =~ ^[1-9][0-9]*$ ]] || { echo "RESULTS_ROWS: '+$modifier' in '$1': +kp takes a positive count (e.g. +kp16)" >&2; exit 2; }
                args+=(--model.init_args.keypoints "${modifier#kp}") ;;
      kpt[0-9]*) [[ ${modifier#kpt} =~ ^[0-9]*\.?[0-9]+$ ]] || { echo "RESULTS_ROWS: '+$modifier' in '$1': +kpt takes a number (e.g. +kpt0.1)" >&2; exit 2; }
                 args+=(--model.init_args.keypoint_temperature "${modifier#kpt}") ;;
      kpf) args+=(--model.init_args.keypoint_features true) ;;
      kpz) args+=(--model.init_args.keypoint_zero_init true) ;;
      ep[0-9]*) [[ ${modifier#ep} =~ ^[1-9][0-9]*$ ]] || { echo "RESULTS_ROWS: '+$modifier' in '$1': +ep takes a positive count of epochs (e.g. +ep20)" >&2; exit 2; }
                args+=(--trainer.max_epochs "${modifier#ep}") ;;
      tpn[0-9]*) [[ ${modifier#tpn} =~ ^[1-9][0-9]*$ ]] || { echo "RESULTS_ROWS: '+$modifier' in '$1': +tpn takes a positive width (e.g. +tpn256)" >&2; exit 2; }
                 args+=(--model.init_args.token_pointnet "${modifier#tpn}") ;;
      *) echo "RESULTS_ROWS: unknown modifier '+$modifier' in '$1' (allowed: $MODIFIERS)" >&2; exit 2 ;;
    esac
  done
}
run_name() { name="$PREFIX$1-$2"; [ "$3" = 0 ] || name+="-s$3"; }

# Every value checked before any long work.
for row in ${ROWS//,/ }; do row_args "$row"; done
for task in ${TASKS//,/ }; do
  [[ " ${TASK_NAMES[*]} " == *" $task "* ]] || { echo "RESULTS_TASKS: unknown task '$task' (allowed: ${TASK_NAMES[*]})" >&2; exit 2; }
done
for seed in ${SEEDS//,/ } ${EVAL_SEEDS//,/ }; do
  [[ $seed =~ ^[0-9]+$ ]] || { echo "RESULTS_SEEDS / RESULTS_EVAL_SEEDS: '$seed' is not a non-negative integer" >&2; exit 2; }
done
[[ $EPISODES =~ ^[1-9][0-9]*$ ]] || { echo "RESULTS_EPISODES: '$EPISODES' is not a positive integer" >&2; exit 2; }
[ "$DATA" != runs/data/paper13 ] || [ "$EPISODES" = 20 ] || {
  echo "RESULTS_EPISODES: runs/data/paper13 holds the stage-1 encoder's 20 demonstrations per task (allowed: 20; set DATA_DIR for $EPISODES)" >&2; exit 2; }
if [ "$OUT" = docs/results/single-task ]; then
  for seed in ${EVAL_SEEDS//,/ }; do
    [[ " ${SELECTION_SEEDS[*]} " == *" $seed "* ]] && { echo "RESULTS_EVAL_SEEDS: seed $seed chose stage-2 settings (scripts/results_stage2.sh) and cannot score the table (allowed: any other, the protocol's 1,2)" >&2; exit 2; }
  done
fi
[ -f "$ENCODER" ] || [ -z "${needs_encoder:-}" ] || {
  echo "the stage-1 encoder $ENCODER is missing: run scripts/results_representation.sh first" >&2; exit 2; }
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }
mkdir -p "$OUT"

log "collect $EPISODES demonstrations of $TASKS into $DATA (done: nothing to do)"
"${CLI[@]}" collect --tasks "$TASKS" --episodes "$EPISODES" --out "$DATA" --seed 0 --no-rgb --workers 2 --no-progress

runs=()
for task in ${TASKS//,/ }; do
  for seed in ${SEEDS//,/ }; do
    for row in ${ROWS//,/ }; do
      run_name "$row" "$task" "$seed"
      run="runs/policy-mlp-cpu/$name"
      runs+=("$run")
      if [ ! -f "$run/done" ]; then
        row_args "$row"
        log "fit $name"
        "${CLI[@]}" fit -c "$PRESET" -c configs/policy/val-curves.yaml "${args[@]}" \
          --data.init_args.data_dir "$DATA" --data.init_args.tasks "$task" --trainer.logger.init_args.version "$name" \
          --seed_everything "$seed" --trainer.enable_progress_bar false --trainer.plugins null --ckpt_path last
        touch "$run/done"
      fi
      json="$OUT/$name.json"
      if [ ! -f "$json" ]; then
        log "eval $name: 25 rollouts on each of evaluation seeds $EVAL_SEEDS"
        "${CLI[@]}" eval --ckpt "$run/checkpoints/last.ckpt" --tasks "$task" --episodes 25 --seeds "$EVAL_SEEDS" \
          --workers 2 --out "$json" --no-progress
      fi
    done
  done
done

"$PYTHON" scripts/results_val_curves.py "${runs[@]}" --out "$OUT/${PREFIX}val-curves.csv"
"$PYTHON" scripts/results_table.py "$OUT" --tasks "$TASKS" --prefix "$PREFIX" --rows "$ROWS"
