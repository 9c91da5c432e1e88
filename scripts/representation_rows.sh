# Sourced by scripts/results_representation.sh and scripts/results_probe_per_axis.sh: the representation
# section's encoders, each built once (rerunning skips what is done), and their probes. The caller sets
# PYTHON, DATA (the stores fits train on and probes read), OUT (where probe JSONs go) and PROBE_TASKS.
CLI=("$PYTHON" -m lift3dvla.cli)
log() { echo "== $(date +%H:%M:%S) $*"; }

gcmae() {  # gcmae VERSION [overrides...]: one resumable GC-MAE fit into runs/gcmae-cpu/VERSION
  local version=$1; shift
  if [ ! -f "runs/gcmae-cpu/$version/done" ]; then
    log "GC-MAE $version"
    "${CLI[@]}" fit -c configs/gcmae/cpu.yaml --data.init_args.data_dir "$DATA" --trainer.logger.init_args.version "$version" \
      --trainer.enable_progress_bar false --trainer.plugins null "$@" --ckpt_path last  # float32, as recorded
    touch "runs/gcmae-cpu/$version/done"
  fi
}
probe() {  # probe ROW ENCODER [tasks]: $OUT/probe-ROW.json from the stores in $DATA
  local json="$OUT/probe-$1.json"
  [ -f "$json" ] && return
  log "probe $1 on $DATA"
  mkdir -p "$OUT"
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
pointnet() {  # pointnet TASK: PointNet trained end to end by the policy on TASK (runs/policy-mlp-cpu/pointnet-TASK)
  policy "pointnet-$1" "$1" --model.init_args.encoder_path null --model.init_args.encoder lift3dvla.models.PointNetEncoder
}
probe_pointnet() {  # probe_pointnet TASK: that policy's PointNet, probed on TASK only (it trained on it)
  probe "pointnet-$1" "runs/policy-mlp-cpu/pointnet-$1/checkpoints/last.ckpt" "$1"
}
fresh_encoder() {  # fresh_encoder VARIANT (faces-grid, e.g. consistent-oriented): runs/fresh-VARIANT.pt, weights seed 0
  local file="runs/fresh-$1.pt"
  [ -f "$file" ] || "$PYTHON" -c "
import sys, torch
from lift3dvla.models import LiftedPointEncoder
torch.manual_seed(0)
faces, grid = sys.argv[1].split('-')
LiftedPointEncoder(faces=faces, scratch_grid=grid).save_export(sys.argv[2])" "$1" "$file"
}
probe_fresh() { probe "fresh-$1" "runs/fresh-$1.pt"; }  # probe_fresh VARIANT
FRESH_VARIANTS="outside-axis consistent-axis consistent-oriented"
# main's encoder before the section's fixes, as docs/results.md's single-task table had it (the CPU preset's
# settings then, stopped at step 150; frame_gap 1; one task, button-press, the quickstart's).
before_encoder() {
  gcmae before --data.init_args.tasks button-press --data.init_args.frame_gap 1 --trainer.max_steps 150 \
    --trainer.val_check_interval 50 --model.init_args.dynamic_residual false \
    --model.init_args.encoder.init_args.faces outside --model.init_args.encoder.init_args.scratch_grid axis
}
probe_before() { probe before runs/gcmae-cpu/before/checkpoints/encoder.pt; }
screening_encoder() {  # screening_encoder STUDY PARAM VALUE SEED: the encoder.pt of that screening trial, once COMPLETE;
  # on a machine without that trial's runs/ (the study travels as a committed snapshot, the runs do not) the
  # trial's recorded pretrain command runs again into the same directory first (resumable: ckpt_path last);
  # with DRY_RUN set it only prints the path, saying on stderr whether a real run would rebuild it
  DRY_RUN=${DRY_RUN:-} "$PYTHON" - "$@" <<'PY'
import os
import subprocess
import sys
from pathlib import Path

import optuna

study, param, value, seed = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
optuna.logging.set_verbosity(optuna.logging.WARNING)
screening = optuna.load_study(study_name=study, storage="sqlite:///runs/sweeps/optuna.db")
trials = screening.trials
done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE
        and t.params.get(param) == value and t.params.get("seed") == seed]
if not done:  # an encoder.pt is written at every checkpoint, so a running trial's is not the trial's result
    sys.exit(f"{study}: no COMPLETE trial with {param}={value}, seed {seed} yet (scripts/results_ablations.sh runs it)")
command = done[-1].user_attrs["config"]["pretrain"]
flags = dict(arg[2:].split("=", 1) for arg in command if arg.startswith("--") and "=" in arg)
log_dir = Path(*(flags[f"trainer.logger.init_args.{key}"] for key in ("save_dir", "name", "version")))
encoder, rebuilding = log_dir / "checkpoints" / "encoder.pt", log_dir / "REBUILDING"
missing = not encoder.is_file() or rebuilding.is_file()  # REBUILDING: a rebuild was cut off, its encoder.pt is partial
if missing:
    print(f"{study}: trial {done[-1].number}'s {encoder} is {'partial' if encoder.is_file() else 'not on this machine'}: "
          + ("a run that is not dry pretrains it again" if os.environ["DRY_RUN"]
             else f"running its pretrain again (log: {log_dir}.log)"), file=sys.stderr)
if missing and not os.environ["DRY_RUN"]:
    log_dir.mkdir(parents=True, exist_ok=True)
    rebuilding.touch()
    with open(f"{log_dir}.log", "a") as out:
        if subprocess.run([sys.executable, "-m", "lift3dvla.cli", *command, "--ckpt_path", "last"],
                          stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode:
            sys.exit(f"{study}: rebuilding trial {done[-1].number}'s encoder failed; see {log_dir}.log")
    rebuilding.unlink()
    # the same command and seed, but not always the same numbers (bf16 or float32, as this CPU allows)
    from lift3dvla.sweeps.stages import scalars
    metric = screening.user_attrs["definition"]["metric"]
    recorded, rebuilt = done[-1].user_attrs["metrics"]["pretrain"].get(metric), scalars(log_dir).get(metric)
    print(f"{study}: trial {done[-1].number}'s encoder rebuilt: {metric} {rebuilt} (the trial's: {recorded})",
          file=sys.stderr)
print(encoder.resolve())  # absolute, as the trials record their log_dir
PY
}
