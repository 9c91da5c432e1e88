# TPE over the learning rates of both stages and GC-MAE's lambda (the dynamic loss weight), with
# median pruning on the rollout success that fine-tuning logs every few epochs.
#   lift3dvla sweep sweeps/tune.yaml [--n-trials 10] [--workers 2] [--dry-run]
description: TPE over pretrain lr, finetune lr and lambda
preset: cpu
presets:
  cpu:
    pretrain: configs/gcmae/cpu.yaml
    finetune: configs/policy/mlp-cpu.yaml
  paper:
    pretrain: configs/gcmae/paper.yaml
    finetune: configs/policy/mlp-paper.yaml
    overrides:
      pretrain: {model.init_args.encoder.init_args.pretrained_path: /models/clip-vit-b16/open_clip_pytorch_model.bin}
stages: [pretrain, finetune]
space:
  pretrain_lr: {stage: pretrain, key: model.init_args.lr, low: 1.0e-5, high: 3.0e-3, log: true}
  finetune_lr: {stage: finetune, key: model.init_args.lr, low: 1.0e-4, high: 1.0e-2, log: true}
  dynamic_weight: {stage: pretrain, key: model.init_args.dynamic_weight, low: 0.1, high: 4.0, log: true}
seeds: [0]
objective: {metric: rollout/success_mean, direction: maximize}
sampler: {name: tpe, n_trials: 30, seed: 0}
pruner: {class: MedianPruner, n_startup_trials: 4, n_warmup_steps: 0}
plot: bars
