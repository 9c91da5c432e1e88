# Pretraining-data ablation: GC-MAE on a fraction of the pretraining episodes (paper: 20K samples
# 85.6, 140K samples 88.6, i.e. 1/7 and all). The fraction is the point; the episodes per task it
# keeps depend on the preset's data (cpu: the quickstart's 20 episodes, paper: 100 per task).
#   lift3dvla sweep sweeps/pretrain_data.yaml [--preset paper] [--dry-run]
description: fraction of the GC-MAE pretraining episodes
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
  fraction:
    stage: pretrain
    key: data.init_args.max_episodes
    labels: [0.14, 0.25, 0.5, 1.0]
    values:
      cpu: [3, 5, 10, 20]
      paper: [14, 25, 50, 100]
seeds: [0, 1, 2]
objective: {metric: rollout/success_mean, direction: maximize}
sampler: grid
pruner: null
plot: curve
paper: {0.14: 85.6, 1.0: 88.6}
