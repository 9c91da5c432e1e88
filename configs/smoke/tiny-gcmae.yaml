# Smoke override for the GC-MAE presets (configs/gcmae/*.yaml), read as the last -c: the preset's own
# settings (precision, LoRA, trainable set, masking, loss, optimiser, callbacks) at toy size on one CPU,
# 2 steps, one validation batch, the encoder.pt export that stage 2 reads.
#   lift3dvla fit -c configs/gcmae/paper.yaml -c configs/smoke/tiny-gcmae.yaml \
#     --data.init_args.data_dir DIR --data.init_args.tasks TASK
# -> runs/smoke/gcmae/version_<n>/checkpoints/encoder.pt. The paper's CLIP ViT-B/16 from a local weights
# file becomes a random 1-block vit_tiny (pretrained_path: null builds the backbone from scratch, with
# its fixed sine-cosine grid; nothing is read or downloaded), keeping the preset's LoRA rank and
# trainable set; bf16-mixed runs as CPU autocast.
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
      name: gcmae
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
      init_args:
        window: 1
    - class_path: lift3dvla.callbacks.PointCloudViews
      init_args:
        every_n_steps: 1
    - class_path: lift3dvla.callbacks.FeatureProbe
      init_args:
        max_tasks: 2
        stride: 4
model:
  init_args:
    encoder:
      class_path: lift3dvla.models.LiftedPointEncoder
      init_args:
        backbone: vit_tiny_patch16_224
        pretrained_path: null
        depth: 1
        num_groups: 16
        group_size: 8
    decoder_depth: 1
    reference_steps: 10  # the trivial reference's fit: 300 Adam steps in the presets
data:
  init_args:
    batch_size: 2
    num_workers: 0
