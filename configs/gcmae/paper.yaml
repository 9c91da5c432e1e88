# GC-MAE as in the paper (Sec. Pretraining Configuration): CLIP ViT-B/16 from a local weights file,
# LoRA + tokenizer trainable, AdamW (0.9, 0.999), lr 1e-4, cosine with 10% linear warm-up,
# 15 epochs, global batch 4096, bf16. For several GPUs add -c configs/trainer/ddp.yaml.
#   lift3dvla fit -c configs/gcmae/paper.yaml -c configs/trainer/ddp.yaml \
#     --model.init_args.encoder.init_args.pretrained_path /path/to/open_clip_pytorch_model.bin \
#     --data.init_args.data_dir data/metaworld
seed_everything: 0
trainer:
  accelerator: gpu
  devices: auto
  precision: bf16-mixed
  max_epochs: 15
  log_every_n_steps: 20
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: gcmae-paper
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
        every_n_steps: 500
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
        backbone: vit_base_patch16_clip_224
        pretrained_path: null  # required: a local CLIP ViT-B/16 weights file or directory
        depth: null
        num_groups: 128
        group_size: 32
        front_view: camera
        lora_rank: 8
        lora_alpha: 16
        trainable: lora+tokenizer
    mask_ratio: 0.6
    mask_type: random
    decoder_depth: 4
    decoder_heads: 8
    objective: full
    dynamic_weight: 1.0
    dynamic_residual: true
    lr: 1.0e-4
    weight_decay: 0.05
    betas: [0.9, 0.999]
    warmup_fraction: 0.1
data:
  class_path: lift3dvla.data.GeometryDataModule
  init_args:
    data_dir: data/metaworld
    # The paper's 13 tasks, the single-task table's hard ones first (FeatureProbe reads the first two).
    tasks: hand-insert,shelf-place,push-wall,button-press,drawer-open,reach,assembly,bin-picking,box-close,dial-turn,hammer,peg-unplug-side,sweep-into
    # Per device: 4096 / (devices x nodes). 8 GPUs -> 512.
    batch_size: 512
    num_workers: 8
    frame_gap: 8       # the next frame at 10 Hz (MetaWorld steps at 80 Hz); 1 for datasets recorded at 3-15 Hz
    val_episodes: 0.05
