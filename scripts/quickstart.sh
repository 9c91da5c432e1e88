#!/usr/bin/env bash
# Quickstart: the whole single-task pipeline on CPU, each step saying what it did.
# `make quickstart` runs this with QUICKSTART_DIR set. Rerunning resumes every step.
set -euo pipefail
cd "$(dirname "$0")/.."
Q=${QUICKSTART_DIR:-runs/quickstart}
PYTHON=${PYTHON:-.venv/bin/python}
TASK=${QUICKSTART_TASK:-button-press}
CLI=("$PYTHON" -m lift3dvla.cli)
LOG=(--trainer.logger.init_args.save_dir "$Q/runs" --trainer.logger.init_args.version quickstart)
start=$(date +%s)

echo "== 1. collect demonstrations: 20 $TASK episodes (1024-point clouds + RGB) into $Q/data"
"${CLI[@]}" collect --tasks "$TASK" --episodes 20 --out "$Q/data" --seed 0 --no-progress

echo "== 2. GC-MAE pretraining of the lifted encoder (configs/gcmae/cpu.yaml, 400 of its 2000 steps, one task)"
"${CLI[@]}" fit -c configs/gcmae/cpu.yaml --data.init_args.data_dir "$Q/data" --data.init_args.tasks "$TASK" \
  --trainer.max_steps 400 --trainer.val_check_interval 100 "${LOG[@]}" --ckpt_path last
ENCODER="$Q/runs/gcmae-cpu/quickstart/checkpoints/encoder.pt"
echo "   encoder export: $ENCODER"

echo "== 3. policy fine-tuning with rollout evaluation (configs/policy/mlp-cpu.yaml)"
"${CLI[@]}" fit -c configs/policy/mlp-cpu.yaml --model.init_args.encoder_path "$ENCODER" \
  --data.init_args.data_dir "$Q/data" --data.init_args.tasks "$TASK" "${LOG[@]}" --ckpt_path last
POLICY="$Q/runs/policy-mlp-cpu/quickstart/checkpoints/last.ckpt"

echo "== 4. evaluation: 10 rollouts on evaluation seeds"
"${CLI[@]}" eval --ckpt "$POLICY" --tasks "$TASK" --episodes 10 --seeds 0 --workers 2 --out "$Q/eval.json" --no-progress

cat <<DONE

quickstart finished in $(( ($(date +%s) - start) / 60 )) min:
  demonstrations  $Q/data/$TASK.zarr
  encoder         $ENCODER
  policy          $POLICY
  results         $Q/eval.json
  TensorBoard     .venv/bin/tensorboard --logdir $Q/runs
DONE
