# Mask-ratio ablation (METHOD.md, "Ablations the sweeps reproduce"), in two levels. The paper shows only a
# figure, best at 0.6.
#   screening:    GC-MAE pretraining at every ratio, 3 seeds, scored by the feature probe's R^2 (how linearly
#                 the encoder's mean token gives the first object's position on held-out episodes; the
#                 FeatureProbe callback of the GC-MAE presets): one GC-MAE fit a trial (~25 min on 2 cores);
#   confirmation: pretraining, the single-task policy and 50 rollouts per point and seed, on the screening's
#                 best point, the paper's best (0.6) and the grid's ends (0.2, 0.9): ~45 min a trial.
#   lift3dvla sweep sweeps/mask_ratio.yaml --level screening      [--preset paper] [--dry-run]   # study mask_ratio-cpu-screen
#   lift3dvla sweep sweeps/mask_ratio.yaml --level confirmation   [--preset paper] [--dry-run]   # study mask_ratio-cpu-confirm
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
stages: [pretrain, finetune, evaluate]   # a trial's stages at the confirmation; the screening only pretrains
space:
  mask_ratio:
    stage: pretrain
    key: model.init_args.mask_ratio
    values: [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
seeds: [0, 1, 2]
screening:     # pretraining alone (study <file stem>-<preset>-screen)
  objective: {metric: probe/mean/object, direction: maximize}   # R^2 on held-out episodes
confirmation:  # the stages above, on a few points (study <file stem>-<preset>-confirm)
  objective: {metric: rollout/success_mean, direction: maximize}
  evaluate: {episodes: 50, seeds: [1]}   # 50 rollouts per point and seed (seed 1: the fit's own rollouts use 0)
  points: [best, paper, ends]   # the screening's best, the paper's best, the grid's first and last
sampler: grid
pruner: null   # an ablation needs every seed of every point; pruning would bias the means
plot: curve
paper: {0.6: best}   # "best at 0.6" is all the paper states in numbers
