# Mask-ratio ablation (METHOD.md, "Ablations the sweeps reproduce"): GC-MAE pretraining at each ratio,
# then the single-task policy, then rollouts. The paper shows only a figure, best at 0.6.
#   lift3dvla sweep sweeps/mask_ratio.yaml [--preset paper] [--storage postgresql://...] [--dry-run]
description: GC-MAE mask ratio 0.2 ... 0.9 (paper best at 0.6, figure only)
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
  mask_ratio:
    stage: pretrain
    key: model.init_args.mask_ratio
    values: [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
seeds: [0, 1, 2]
objective: {metric: rollout/success_mean, direction: maximize}
sampler: grid
pruner: null   # an ablation needs every seed of every point; pruning would bias the means
plot: curve
paper: {0.6: best}   # "best at 0.6" is all the paper states in numbers
