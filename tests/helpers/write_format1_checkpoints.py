"""Run with the lift3dvla of commit de613c3 on PYTHONPATH (tests/test_checkpoint_formats.py extracts it
with ``git archive``): fits a tiny SingleTaskPolicy and a tiny LayerwiseVLA for two steps, as that code
did, and writes their checkpoints (format 1: the LightningModule's class, flat hyperparameters, weights
without the ``policy.`` prefix) with one batch and the actions each predicted for it.

    python write_format1_checkpoints.py STORE_DIR OUT_DIR
"""

import sys
from pathlib import Path

import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo)
import torch
from lightning.pytorch import Trainer

from lift3dvla.data import ActionChunkDataModule
from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
from lift3dvla.training import LayerwiseVLA, SingleTaskPolicy


def main(store_dir: str, out: str) -> None:
    assert not hasattr(__import__("lift3dvla"), "policies") and "policies" not in sys.modules, "not the format-1 code"
    torch.manual_seed(0)
    modules = {
        "mlp": SingleTaskPolicy(encoder=PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), hidden_dim=32, horizon=2),
        "vla": LayerwiseVLA(encoder=LiftedPointEncoder(depth=1, num_groups=8, group_size=8, trainable="none"), llm_layers=2,
                            llm_width=32, llm_heads=2, num_action_layers=2, layer_stride=1, horizon=2, lr=1e-3),
    }
    for name, module in modules.items():
        data = ActionChunkDataModule(store_dir, "reach", batch_size=8, num_points=64, horizon=2, val_episodes=0.0)
        trainer = Trainer(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                          enable_model_summary=False, default_root_dir=out)
        trainer.fit(module, datamodule=data)
        trainer.save_checkpoint(Path(out) / f"{name}.ckpt")
        batch = next(iter(torch.utils.data.DataLoader(data.train_dataset, batch_size=3)))
        module.eval()
        module.reset()
        with torch.no_grad():
            actions = module.predict_action_chunk(batch)
        torch.save({"batch": batch, "actions": actions, "trained_tasks": list(module.hparams.trained_tasks)},
                   Path(out) / f"{name}.reference.pt")


if __name__ == "__main__":
    main(*sys.argv[1:])
