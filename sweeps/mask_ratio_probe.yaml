# Mask-ratio screen by feature probe: GC-MAE pretraining only, scored by how linearly the encoder's
# mean token gives the first object's position on held-out episodes (the FeatureProbe callback of
# configs/gcmae/cpu.yaml, R^2). Minutes per point instead of the hours of sweeps/mask_ratio.yaml's
# rollouts, which confirm what this ranks.
#   lift3dvla sweep sweeps/mask_ratio_probe.yaml [--points 0.2,0.6] [--dry-run]
description: GC-MAE mask ratio 0.2 ... 0.9 screened by the feature probe (paper best at 0.6)
preset: cpu
presets:
  cpu:
    pretrain: configs/gcmae/cpu.yaml
  paper:
    pretrain: configs/gcmae/paper.yaml
    overrides:
      pretrain: {model.init_args.encoder.init_args.pretrained_path: /models/clip-vit-b16/open_clip_pytorch_model.bin}
stages: [pretrain]
space:
  mask_ratio:
    stage: pretrain
    key: model.init_args.mask_ratio
    values: [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
seeds: [0, 1, 2]
objective: {metric: probe/mean/object, direction: maximize}
sampler: grid
pruner: null
plot: curve
paper: {0.6: best}
