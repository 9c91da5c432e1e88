# Lift3D-VLA-dagger as in the paper's MetaWorld single-task table: the GC-MAE-pretrained CLIP ViT-B/16
# encoder frozen with LoRA r = 2, pooled [CLS] + state -> BatchNorm MLP (3 x 256), MSE, Adam lr 1e-3
# constant, 100 epochs, batch 16; 25 rollouts every 5 epochs, the best reported.
#   lift3dvla fit -c configs/policy/mlp-paper.yaml --model.init_args.encoder_path runs/gcmae-paper/.../encoder.pt \
#     --data.init_args.tasks hand-insert
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_epochs: 100
  log_every_n_steps: 20
  check_val_every_n_epoch: 5
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: policy-mlp-paper
  callbacks:
    - class_path: lift3dvla.callbacks.PreciseBatchNorm  # the head's BatchNorm statistics of each epoch's final weights
      init_args:
        num_batches: 50
    - class_path: lift3dvla.callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 5
        episodes: 25
        workers: 8
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the best rollout success
      init_args:
        monitor: rollout/success_mean
        mode: max
        save_on_train_epoch_end: true
        every_n_epochs: 5   # the epochs RolloutEvaluation runs on
        filename: "best-{epoch:03d}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt every epoch, for --ckpt_path last
      init_args:
        save_last: link   # last.ckpt links to the newest epoch's file (with save_top_k 0 it is written only at the end)
        save_on_train_epoch_end: true
model:
  class_path: lift3dvla.training.SingleTaskPolicy
  init_args:
    encoder_path: null   # required: the stage-1 encoder export
    observation: points
    lora_rank: 2
    encoder_trainable: lora
    horizon: 1
    execute_steps: 1
    lr: 1.0e-3
data:
  class_path: lift3dvla.data.ActionChunkDataModule
  init_args:
    data_dir: data/metaworld
    tasks: hand-insert
    batch_size: 16
    num_workers: 4
    horizon: 1
    val_episodes: 0.1
