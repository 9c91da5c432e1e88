# GC-MAE pretraining on a laptop-class CPU: the from-scratch small lifted ViT, every parameter learns.
# lift3dvla fit -c configs/gcmae/cpu.yaml [--data.init_args.data_dir DIR] [--data.init_args.tasks reach,drawer-open]
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 400     # about 6 minutes on a 2-core CPU at batch 32
  max_epochs: -1
  log_every_n_steps: 10
  val_check_interval: 50
  check_val_every_n_epoch: null
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: gcmae-cpu
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_last: true
        filename: "best-{epoch:02d}-{step}"
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: lift3dvla.callbacks.EncoderExport
    - class_path: lift3dvla.callbacks.Throughput
    - class_path: lift3dvla.callbacks.PointCloudViews
      init_args:
        every_n_steps: 50
model:
  class_path: lift3dvla.training.GCMAE
  init_args:
    encoder:
      class_path: lift3dvla.models.LiftedPointEncoder
      init_args:
        backbone: vit_tiny_patch16_224
        depth: 6
        num_groups: 128
        group_size: 32
        front_view: camera
        trainable: all
    mask_ratio: 0.6
    mask_type: random
    decoder_depth: 4
    decoder_heads: 8
    objective: full
    dynamic_weight: 1.0
    # From scratch at batch 32 a larger rate than the paper's 1e-4 (pretrained ViT, batch 4096) is needed.
    lr: 1.0e-3
    weight_decay: 0.05
    warmup_fraction: 0.1
data:
  class_path: lift3dvla.data.GeometryDataModule
  init_args:
    data_dir: runs/quickstart/data
    tasks: button-press
    batch_size: 32
    num_workers: 1
    frame_gap: 1
    val_episodes: 0.2
    seed: 0
