# Decoder-depth ablation: GC-MAE with 1, 2, 4 or 16 decoder blocks (paper: 84.3 / 86.1 / 86.6 / 87.2).
#   lift3dvla sweep sweeps/decoder_depth.yaml [--preset paper] [--dry-run]
description: GC-MAE decoder depth 1 / 2 / 4 / 16
preset: cpu
presets:
  cpu:
    pretrain: configs/gcmae/cpu.yaml
    finetune: configs/policy/mlp-cpu.yaml
    evaluate: {episodes: 10, seeds: [1], workers: 2}   # seed 1: the fit's own rollouts use seed 0
  paper:
    pretrain: configs/gcmae/paper.yaml
    finetune: configs/policy/mlp-paper.yaml
    evaluate: {episodes: 25, seeds: [1, 2, 3], workers: 8}
    overrides:
      pretrain: {model.init_args.encoder.init_args.pretrained_path: /models/clip-vit-b16/open_clip_pytorch_model.bin}
stages: [pretrain, finetune, evaluate]
space:
  decoder_depth:
    stage: pretrain
    key: model.init_args.decoder_depth
    values: [1, 2, 4, 16]
seeds: [0, 1, 2]
objective: {metric: rollout/success_mean, direction: maximize}
sampler: grid
pruner: null
plot: bars
paper: {1: 84.3, 2: 86.1, 4: 86.6, 16: 87.2}
