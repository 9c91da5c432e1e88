# Lift3D-VLA-dagger on CPU: the stage-1 encoder (LoRA r = 2, every parameter trained, the point tokens'
# mean and max pooled) + a BatchNorm MLP head, one task, Adam 1e-3 decayed to 0 (cosine) over 10 epochs,
# with rollout evaluation in MetaWorld during training. configs/policy/mlp-paper.yaml keeps the paper's
# settings (frozen encoder with LoRA, CLS token, constant lr, 100 epochs).
#   lift3dvla fit -c configs/policy/mlp-cpu.yaml \
#     --model.init_args.encoder_path runs/gcmae-cpu/version_0/checkpoints/encoder.pt \
#     --data.init_args.data_dir runs/quickstart/data --data.init_args.tasks button-press
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  # bf16-mixed where this CPU has bf16 instructions (AMX-BF16, AVX512-BF16), float32 elsewhere; the log
  # says which (lift3dvla/training/precision.py). --trainer.plugins null: float32 everywhere.
  plugins:
    - class_path: lift3dvla.training.precision.Bf16WhereSupported
  max_epochs: 10
  log_every_n_steps: 10
  check_val_every_n_epoch: 5
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: policy-mlp-cpu
  callbacks:
    - class_path: lift3dvla.callbacks.PreciseBatchNorm  # the head's BatchNorm statistics of each epoch's final weights
      init_args:
        num_batches: 50
    - class_path: lift3dvla.callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 5
        episodes: 10
        workers: 2
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best rollout success
      init_args:
        monitor: rollout/success_mean
        mode: max
        save_on_train_epoch_end: true
        every_n_epochs: 5   # the epochs RolloutEvaluation runs on
        filename: "best-{epoch:02d}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt every epoch, for --ckpt_path last
      init_args:
        save_last: link   # last.ckpt links to the newest epoch's file (with save_top_k 0 it is written only at the end)
        save_on_train_epoch_end: true
model:
  class_path: lift3dvla.training.SingleTaskPolicy
  init_args:
    encoder_path: null   # stage-1 encoder.pt or GC-MAE checkpoint; null: see `encoder`
    observation: points
    lora_rank: 2
    encoder_trainable: all   # with mean_max: PointNet's validation loss (docs/results.md, "Stage 2")
    pooling: mean_max        # the mean and max of the point tokens, which GC-MAE trains (the CLS token: `encoder`)
    horizon: 1
    execute_steps: 1
    hidden_dim: 256
    num_layers: 3
    lr: 1.0e-3
    lr_schedule: cosine      # to 0 over the fit: at a constant 1e-3 the last epoch scores a random draw (docs/results.md)
data:
  class_path: lift3dvla.data.ActionChunkDataModule
  init_args:
    data_dir: runs/quickstart/data
    tasks: button-press
    batch_size: 32
    num_workers: 1
    horizon: 1
    val_episodes: 0.1
    seed: 0
