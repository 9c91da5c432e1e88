# Smoke override for the single-task policy presets (configs/policy/mlp-*.yaml), read as the last -c:
# the preset's own settings (precision, stage-2 LoRA rank on the stage-1 encoder, trainable set,
# pooling, head, optimiser, callbacks) on a smoke run's encoder.pt, 2 steps on one CPU, then 1 rollout
# of 5 steps in this process.
#   lift3dvla fit -c configs/policy/mlp-paper.yaml -c configs/smoke/tiny-mlp.yaml \
#     --model.init_args.encoder_path runs/smoke/gcmae/version_0/checkpoints/encoder.pt \
#     --data.init_args.data_dir DIR --data.init_args.tasks TASK
#   lift3dvla eval --ckpt runs/smoke/mlp/version_0/checkpoints/last.ckpt --episodes 1 --max-steps 5 --workers 0
# Why one file per kind of stage: LightningCLI refuses keys the model does not accept (GC-MAE has no
# llm, the MLP policy no encoder of its own), and a list in a later config replaces the earlier
# one, so trainer.callbacks repeats the presets' callbacks at toy size (tests/test_presets.py checks
# their classes and order against every preset of the kind). The trainer settings are the same in the
# three smoke files, but for the logger's name and the callbacks.
trainer:
  accelerator: cpu
  devices: 1
  num_nodes: 1
  strategy: auto
  max_steps: 2
  max_epochs: 1
  limit_train_batches: 2
  limit_val_batches: 1
  val_check_interval: 2
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/smoke
      name: mlp
  callbacks:
    - class_path: lift3dvla.callbacks.PreciseBatchNorm
      init_args:
        num_batches: 2
    - class_path: lift3dvla.callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 1
        episodes: 1
        max_steps: 5
        workers: 0
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: rollout/success_mean
        mode: max
        save_on_train_epoch_end: true
        every_n_epochs: 1
        filename: "best-{epoch:03d}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: link
        save_on_train_epoch_end: true
data:
  init_args:
    batch_size: 2
    num_workers: 0
