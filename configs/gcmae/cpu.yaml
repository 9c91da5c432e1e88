# GC-MAE pretraining on a laptop-class CPU: the from-scratch small lifted ViT, every parameter learns,
# on the paper's 13 MetaWorld tasks (20 demonstrations each), about 30 minutes on 2 cores.
#   lift3dvla collect --tasks paper13 --episodes 20 --no-rgb --out runs/data/paper13 --workers 2
#   lift3dvla fit -c configs/gcmae/cpu.yaml [--data.init_args.data_dir DIR] [--data.init_args.tasks reach,drawer-open]
# val/static and val/dynamic sit beside val/static_reference and val/dynamic_copy_reference, what
# trivial predictors score on the same groups: a run that learned something ends below both.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  # bf16-mixed where this CPU has bf16 instructions (AMX-BF16, AVX512-BF16), float32 elsewhere; the log
  # says which (lift3dvla/training/precision.py). --trainer.plugins null: float32 everywhere.
  plugins:
    - class_path: lift3dvla.training.precision.Bf16WhereSupported
  max_steps: 2000
  max_epochs: -1
  log_every_n_steps: 10
  val_check_interval: 200
  check_val_every_n_epoch: null
  limit_val_batches: 16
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
        every_n_steps: 200
    - class_path: lift3dvla.callbacks.FeatureProbe   # probe/<feature>/<target>: R^2 on held-out episodes
      init_args:
        max_tasks: 2     # the data's first two tasks: hand-insert and shelf-place below
        stride: 4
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
    dynamic_residual: true
    # From scratch at batch 32 a larger rate than the paper's 1e-4 (pretrained ViT, batch 4096) is needed.
    lr: 1.0e-3
    weight_decay: 0.05
    warmup_fraction: 0.1
data:
  class_path: lift3dvla.data.GeometryDataModule
  init_args:
    data_dir: runs/data/paper13
    # The paper's 13 tasks, the single-task table's hard ones first (FeatureProbe reads the first two).
    tasks: hand-insert,shelf-place,push-wall,button-press,drawer-open,reach,assembly,bin-picking,box-close,dial-turn,hammer,peg-unplug-side,sweep-into
    batch_size: 32
    num_workers: 1
    frame_gap: 8       # 10 Hz at MetaWorld's 80 Hz: at 1 the next frame is almost a copy of this one
    val_episodes: 0.2
    seed: 0
