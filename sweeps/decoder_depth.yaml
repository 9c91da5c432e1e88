# Decoder-depth ablation: GC-MAE with 1, 2, 4 or 16 decoder blocks (paper: 84.3 / 86.1 / 86.6 / 87.2), in two
# levels: a feature-probe screening of every depth, then rollouts of the screening's best, the paper's best
# (16) and the ends (1, 16).
#   lift3dvla sweep sweeps/decoder_depth.yaml --level screening|confirmation [--preset paper] [--dry-run]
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
stages: [pretrain, finetune, evaluate]   # a trial's stages at the confirmation; the screening only pretrains
space:
  decoder_depth:
    stage: pretrain
    key: model.init_args.decoder_depth
    values: [1, 2, 4, 16]
seeds: [0, 1, 2]
screening:     # pretraining alone (study <file stem>-<preset>-screen)
  objective: {metric: probe/mean/object, direction: maximize}   # R^2 on held-out episodes
confirmation:  # the stages above, on a few points (study <file stem>-<preset>-confirm)
  objective: {metric: rollout/success_mean, direction: maximize}
  evaluate: {episodes: 50, seeds: [1]}   # 50 rollouts per point and seed (seed 1: the fit's own rollouts use 0)
  points: [best, paper, ends]   # the screening's best, the paper's best, the grid's first and last
sampler: grid
pruner: null
plot: bars
paper: {1: 84.3, 2: 86.1, 4: 86.6, 16: 87.2}
