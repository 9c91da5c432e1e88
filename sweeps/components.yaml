# Component ablation (single-task mean): the RGB baseline (the ViT on images), 2ML (2D model lifting:
# the lifted encoder without GC-MAE), 2ML + the static or the dynamic GC-MAE branch, full GC-MAE.
# The paper's "2ML + RGB/depth reconstruction" row (83.8) has no counterpart here.
# CPU: the from-scratch small ViT learns everything; paper: CLIP ViT-B/16 with LoRA (weights file below).
# Two levels: the screening probes the three GC-MAE objectives after pretraining (the RGB baseline and 2ML
# have no pretraining to probe); the confirmation rolls out the screening's best, the paper's best
# (full GC-MAE), the ends (the RGB baseline, full GC-MAE) and 2ML, the lifting without GC-MAE.
#   lift3dvla sweep sweeps/components.yaml --level screening|confirmation [--preset paper] [--dry-run]
description: RGB baseline, 2ML, 2ML + static, 2ML + dynamic, full GC-MAE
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
  component:
    choices:
      rgb_baseline:
        stages: [finetune, evaluate]
        finetune:
          model.init_args.observation: rgb
          model.init_args.encoder:
            class_path: lift3dvla.models.LiftedPointEncoder
            init_args: {image_path: true, depth: 6, trainable: all}
          data.init_args.rgb: true
        presets:
          paper:
            finetune:
              model.init_args.encoder:
                class_path: lift3dvla.models.LiftedPointEncoder
                init_args: &clip {backbone: vit_base_patch16_clip_224, pretrained_path: /models/clip-vit-b16/open_clip_pytorch_model.bin,
                                  depth: null, lora_rank: 2, trainable: lora, image_path: true}
      2ml:
        stages: [finetune, evaluate]
        finetune:
          model.init_args.encoder:
            class_path: lift3dvla.models.LiftedPointEncoder
            init_args: {depth: 6, trainable: all}
        presets:
          paper:
            finetune:
              model.init_args.encoder:
                class_path: lift3dvla.models.LiftedPointEncoder
                init_args: {<<: *clip, image_path: false}
      2ml_static: {pretrain: {model.init_args.objective: static}}
      2ml_dynamic: {pretrain: {model.init_args.objective: dynamic}}
      full_gcmae: {pretrain: {model.init_args.objective: full}}
seeds: [0, 1, 2]
screening:     # pretraining alone (study <file stem>-<preset>-screen)
  objective: {metric: probe/mean/object, direction: maximize}   # R^2 on held-out episodes
confirmation:  # the stages above, on a few points (study <file stem>-<preset>-confirm)
  objective: {metric: rollout/success_mean, direction: maximize}
  evaluate: {episodes: 50, seeds: [1]}   # 50 rollouts per point and seed (seed 1: the fit's own rollouts use 0)
  points: [best, paper, ends, 2ml]   # the screening's best, the paper's best, the grid's first and last, 2ML
sampler: grid
pruner: null
plot: bars
paper: {rgb_baseline: 68.2, 2ml: 81.2, 2ml_static: 85.8, 2ml_dynamic: 86.1, full_gcmae: 88.6}
