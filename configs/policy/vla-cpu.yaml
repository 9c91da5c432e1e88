# Lift3D-VLA, multi-task, on a laptop-class CPU: the frozen stage-1 encoder's point tokens and the
# instruction into a small LLaMA (8 layers, width 128, 4 heads, byte tokenizer) trained from scratch;
# 4-step action chunks denoised by layers 6 and 8 (n = 2, s = 2), DDPM 100 steps / DDIM 4 steps.
#   lift3dvla collect --tasks button-press,drawer-open,reach,hand-insert --episodes 20 --out runs/data
#   lift3dvla fit -c configs/policy/vla-cpu.yaml --model.init_args.encoder_path runs/gcmae-cpu/version_0/checkpoints/encoder.pt
#   lift3dvla eval --ckpt runs/policy-vla-cpu/version_0/checkpoints/last.ckpt --episodes 20 --seeds 0,1,2
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  # bf16-mixed where this CPU has bf16 instructions (AMX-BF16, AVX512-BF16), float32 elsewhere; the log
  # says which (lift3dvla/training/precision.py). --trainer.plugins null: float32 everywhere.
  plugins:
    - class_path: lift3dvla.training.precision.Bf16WhereSupported
  max_epochs: 1     # ~500 steps of batch 16: about 10 minutes on a 2-core CPU for 4 tasks x 20 demonstrations
  log_every_n_steps: 10
  check_val_every_n_epoch: 1
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: policy-vla-cpu
  callbacks:
    - class_path: lift3dvla.callbacks.RolloutEvaluation   # a cheap look during training; eval the final checkpoint
      init_args:
        every_n_epochs: 1
        episodes: 5
        workers: 2
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt every epoch: the multi-task protocol scores the final one
      init_args:
        save_last: link   # last.ckpt links to the newest epoch's file (with save_top_k 0 it is written only at the end)
        save_on_train_epoch_end: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  class_path: lift3dvla.training.LayerwiseVLA
  init_args:
    encoder_path: null   # required: the stage-1 encoder.pt (or GC-MAE checkpoint), loaded frozen
    encoder_trainable: none
    llm:
      pretrained_path: null   # null: a fresh small LLaMA from the sizes below
      layers: 8
      width: 128   # 256 costs ~3x the time per step here (about 200 tokens a sample)
      heads: 4
      lora_rank: 0   # full fine-tuning, as the paper
      max_instruction_tokens: 72   # the longest MetaWorld instruction is 68 byte tokens with bos/eos
    action_layers:
      count: 2
      stride: 2
    horizon: 4
    execute_steps: 4
    diffusion:
      train_timesteps: 100
      inference_steps: 4
      use_cache: true
    optimizer:
      # From scratch at batch 16 a larger rate than the paper's 1e-4 (pretrained 7B LLM) is needed.
      lr: 3.0e-4
      weight_decay: 0.01
      warmup_fraction: 0.05
data:
  class_path: lift3dvla.data.ActionChunkDataModule
  init_args:
    data_dir: runs/data
    tasks: button-press,drawer-open,reach,hand-insert
    batch_size: 16
    num_workers: 1
    horizon: 4
    balance_tasks: true
    val_episodes: 0.1
    seed: 0
