# Lift3D-VLA as in the paper: LLaMA-2 7B (32 layers, from a Prismatic VLM, loaded from a local
# directory with its tokenizer), the frozen GC-MAE CLIP ViT-B/16 encoder, n = 4 action layers with
# stride s = 4 (layers 20, 24, 28, 32), H = 4, full fine-tuning at lr 1e-4 for 300 epochs in bf16 on
# the 13 MetaWorld tasks. FSDP shards the LLM's decoder layers; for DDP add -c configs/trainer/ddp.yaml.
#   lift3dvla fit -c configs/policy/vla-paper.yaml --model.init_args.encoder_path runs/gcmae-paper/.../encoder.pt \
#     --model.init_args.llm.pretrained_path checkpoints/prismatic-llama2-7b
#   lift3dvla eval --ckpt runs/policy-vla-paper/version_0/checkpoints/last.ckpt --tasks paper13 --episodes 20 --seeds 0,1,2 --workers 16
seed_everything: 0
trainer:
  accelerator: gpu
  devices: auto
  num_nodes: 1
  precision: bf16-mixed
  max_epochs: 300
  log_every_n_steps: 50
  check_val_every_n_epoch: 10
  strategy:
    class_path: lightning.pytorch.strategies.FSDPStrategy
    init_args:
      sharding_strategy: FULL_SHARD
      auto_wrap_policy:
        - transformers.models.llama.modeling_llama.LlamaDecoderLayer
      activation_checkpointing_policy:
        - transformers.models.llama.modeling_llama.LlamaDecoderLayer
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: policy-vla-paper
  callbacks:
    - class_path: lift3dvla.callbacks.RolloutEvaluation
      init_args:
        every_n_epochs: 50
        episodes: 20
        workers: 16
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: link   # last.ckpt links to the newest epoch's file (with save_top_k 0 it is written only at the end)
        save_on_train_epoch_end: true
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  class_path: lift3dvla.training.LayerwiseVLA
  init_args:
    encoder_path: null      # required: the paper-scale stage-1 encoder.pt
    encoder_trainable: none
    llm:
      pretrained_path: null   # required: a local LLaMA-2 7B directory (config.json, weights, tokenizer)
      lora_rank: 0            # full fine-tuning
      max_instruction_tokens: 48
    action_layers:
      count: 4
      stride: 4
    horizon: 4
    execute_steps: 4
    diffusion:
      train_timesteps: 100
      inference_steps: 4
      use_cache: true
    optimizer:
      lr: 1.0e-4
      weight_decay: 0.0
      warmup_fraction: 0.03
data:
  class_path: lift3dvla.data.ActionChunkDataModule
  init_args:
    data_dir: data/metaworld
    tasks: paper13
    batch_size: 16
    num_workers: 8
    horizon: 4
    balance_tasks: true
    val_episodes: 0.05
