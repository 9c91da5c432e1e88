# Action layers x stride ablation of the layer-wise VLA (multi-task mean in the paper): the action head
# reads `action_layers.count` LLM layers spaced `action_layers.stride` apart. One stage-1 encoder for every
# point (set encoder_path to yours; the default is the quickstart's).
#   lift3dvla sweep sweeps/layers_stride.yaml [--preset paper] [--dry-run]
description: layer-wise VLA, action layers x stride
preset: cpu
presets:
  cpu:
    finetune: configs/policy/vla-cpu.yaml
    evaluate: {episodes: 10, seeds: [1], workers: 2}   # seed 1: the fit's own rollouts use seed 0
    overrides:
      # 16 layers so that 4 layers at stride 4 (4, 8, 12, 16) fit; the CPU preset's 8 would refuse s*(n-1) >= L.
      finetune: {model.init_args.encoder_path: runs/quickstart/runs/gcmae-cpu/quickstart/checkpoints/encoder.pt,
                 model.init_args.llm.layers: 16}
  paper:
    finetune: configs/policy/vla-paper.yaml
    evaluate: {tasks: paper13, episodes: 25, seeds: [1, 2, 3], workers: 8}
    overrides:
      finetune: {model.init_args.encoder_path: runs/gcmae-paper/version_0/checkpoints/encoder.pt}
stages: [finetune, evaluate]
space:
  layers_stride:
    choices:
      1x1: {finetune: {model.init_args.action_layers.count: 1, model.init_args.action_layers.stride: 1}}
      2x1: {finetune: {model.init_args.action_layers.count: 2, model.init_args.action_layers.stride: 1}}
      2x2: {finetune: {model.init_args.action_layers.count: 2, model.init_args.action_layers.stride: 2}}
      2x4: {finetune: {model.init_args.action_layers.count: 2, model.init_args.action_layers.stride: 4}}
      4x1: {finetune: {model.init_args.action_layers.count: 4, model.init_args.action_layers.stride: 1}}
      4x2: {finetune: {model.init_args.action_layers.count: 4, model.init_args.action_layers.stride: 2}}
      4x4: {finetune: {model.init_args.action_layers.count: 4, model.init_args.action_layers.stride: 4}}
seeds: [0, 1, 2]
objective: {metric: rollout/success_mean, direction: maximize}
sampler: grid
pruner: null
plot: table   # labels "<layers>x<stride>": rows layers, columns stride
paper: {1x1: 82.5, 2x1: 84.3, 2x2: 85.1, 2x4: 85.8, 4x1: 84.0, 4x2: 86.3, 4x4: 87.7}
