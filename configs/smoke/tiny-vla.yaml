# Smoke override for the layer-wise VLA presets (configs/policy/vla-*.yaml), read as the last -c: the
# preset's own settings (precision, frozen stage-1 encoder, horizon, diffusion steps, optimiser,
# callbacks) on a smoke run's encoder.pt and a random 2-layer LLaMA, 2 steps on one CPU, then 1
# rollout of 5 steps in this process.
#   lift3dvla fit -c configs/policy/vla-paper.yaml -c configs/smoke/tiny-vla.yaml \
#     --model.init_args.encoder_path runs/smoke/gcmae/version_0/checkpoints/encoder.pt \
#     --data.init_args.data_dir DIR --data.init_args.tasks TASK
# Why one file per kind of stage: LightningCLI refuses keys the model does not accept (GC-MAE has no
# llm, the MLP policy no encoder of its own), and a list in a later config replaces the earlier
# one, so trainer.callbacks repeats the presets' callbacks at toy size (tests/test_presets.py checks
# their classes and order against every preset of the kind). The trainer settings are the same in the
# three smoke files, but for the logger's name and the callbacks.
trainer:
  accelerator: cpu
  devices: 1
  num_nodes: 1
  # vla-paper.yaml's FSDPStrategy: Lightning runs FSDP on CUDA devices only ("The strategy `fsdp`
  # requires a GPU accelerator"), so on a CPU the smoke run trains unsharded; tests/test_presets.py
  # builds the preset's FSDP strategy and checks that its wrap and checkpointing classes are modules
  # of the VLA.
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
      name: vla
  callbacks:
    - class_path: lift3dvla.callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 1
        episodes: 1
        max_steps: 5
        workers: 0
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: link
        save_on_train_epoch_end: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  init_args:
    llm:
      pretrained_path: null   # a random 2-layer LLaMA with the byte tokenizer instead of a local LLaMA-2 7B
      layers: 2
      width: 64
      heads: 2
      max_instruction_tokens: 72   # byte tokens: the longest MetaWorld instruction is 68 (LLaMA's tokenizer: fewer)
    action_layers:
      count: 2    # 2 layers hold n = 2 action layers at stride 1 (the paper's n = 4, s = 4 needs > 12)
      stride: 1
data:
  init_args:
    batch_size: 2
    num_workers: 0
