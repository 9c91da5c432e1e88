# Added after a policy preset (-c configs/policy/mlp-cpu.yaml -c configs/policy/val-curves.yaml): the
# validation loss after every epoch and no rollouts during the fit, for choosing stage-2 settings from
# validation curves; the last epoch's checkpoint is then scored by `lift3dvla eval`.
trainer:
  check_val_every_n_epoch: 1
  callbacks:
    - class_path: lift3dvla.callbacks.PreciseBatchNorm
      init_args:
        num_batches: 50
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt, for --ckpt_path last and eval
      init_args:
        save_last: link
        save_on_train_epoch_end: true
