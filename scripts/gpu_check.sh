#!/usr/bin/env bash
# The paper presets on a GPU for a few steps each, stage 1's encoder.pt into both stage-2 presets:
# configs/gcmae/paper.yaml -> configs/policy/mlp-paper.yaml, configs/policy/vla-paper.yaml, each read
# with its smoke file and then its own accelerator, strategy (vla-paper's FSDP) and loader workers;
# bf16-mixed is the presets'. Prints samples/s and peak GPU memory per stage, then one JSON line.
#   bash scripts/gpu_check.sh            # one GPU
#   bash scripts/gpu_check.sh --cpu      # the same stages on the CPU (GPU_CHECK_ACCELERATOR=cpu), for the logic
# Environment (all optional):
#   CLIP_VIT_PATH  local CLIP ViT-B/16 weights for gcmae/paper.yaml's encoder pretrained_path (else a tiny random ViT)
#   LLM_PATH       local LLaMA directory for vla-paper.yaml's llm.pretrained_path (else a tiny random LLaMA)
#   DATA_DIR       collected stores holding $TASK (else 3 episodes are collected into the work dir)
#   TASK (button-press), STEPS (5), BATCH (16 on a GPU, 2 on a CPU), DEVICES (1),
#   GPU_CHECK_DIR  work directory (else a new one under /tmp), GPU_CHECK_ACCELERATOR (gpu | cpu)
# scripts/gpu_check.py runs each stage (see its opening text for what is kept of each preset).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
ACCELERATOR=${GPU_CHECK_ACCELERATOR:-gpu}
if [[ "${1:-}" == "--cpu" ]]; then ACCELERATOR=cpu; elif [[ -n "${1:-}" ]]; then
  echo "gpu_check.sh: unknown option ${1}; the only one is --cpu" >&2; exit 2
fi
if [[ "$ACCELERATOR" != gpu && "$ACCELERATOR" != cpu ]]; then
  echo "gpu_check.sh: GPU_CHECK_ACCELERATOR=$ACCELERATOR: expected gpu or cpu" >&2; exit 2
fi
if [[ "$ACCELERATOR" == gpu ]] && ! "$PYTHON" -c 'import sys, torch; sys.exit(not torch.cuda.is_available())'; then
  echo "gpu_check.sh: no CUDA device here; --cpu (GPU_CHECK_ACCELERATOR=cpu) runs the same stages on the CPU" >&2; exit 2
fi
for var in CLIP_VIT_PATH LLM_PATH DATA_DIR; do
  if [[ -n "${!var:-}" && ! -e "${!var}" ]]; then echo "gpu_check.sh: $var=${!var}: no such file or directory" >&2; exit 2; fi
done
OUT=${GPU_CHECK_DIR:-$(mktemp -d /tmp/lift3dvla-gpu-check.XXXXXX)}
TASK=${TASK:-button-press}
DATA=${DATA_DIR:-$OUT/data}
STAGE=("$PYTHON" scripts/gpu_check.py stage --out "$OUT" --accelerator "$ACCELERATOR" --steps "${STEPS:-5}"
       --devices "${DEVICES:-1}" ${BATCH:+--batch "$BATCH"})
FIT=(--data.init_args.data_dir "$DATA" --data.init_args.tasks "$TASK")
ENCODER="$OUT/runs/gcmae/gpu-check/checkpoints/encoder.pt"

if [[ -z "${DATA_DIR:-}" ]]; then
  echo "== collect: 3 $TASK episodes into $DATA"
  "$PYTHON" -m lift3dvla.cli collect --tasks "$TASK" --episodes 3 --out "$DATA" --no-rgb --no-progress
fi
echo "== 1/3 configs/gcmae/paper.yaml, encoder: ${CLIP_VIT_PATH:-tiny random ViT}"
"${STAGE[@]}" configs/gcmae/paper.yaml ${CLIP_VIT_PATH:+--weights "$CLIP_VIT_PATH"} -- "${FIT[@]}"
echo "== 2/3 configs/policy/mlp-paper.yaml on $ENCODER"
"${STAGE[@]}" configs/policy/mlp-paper.yaml -- "${FIT[@]}" --model.init_args.encoder_path "$ENCODER"
echo "== 3/3 configs/policy/vla-paper.yaml on $ENCODER, LLM: ${LLM_PATH:-tiny random LLaMA}"
"${STAGE[@]}" configs/policy/vla-paper.yaml ${LLM_PATH:+--weights "$LLM_PATH"} -- "${FIT[@]}" --model.init_args.encoder_path "$ENCODER"
echo "== summary (logs under $OUT/runs)"
"$PYTHON" scripts/gpu_check.py summary "$OUT"
