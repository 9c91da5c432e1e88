"""LightningCLI entry point: any LightningModule / LightningDataModule by class path or config."""

from __future__ import annotations

import sys

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI


def run_lightning_cli(args: list[str]) -> LightningCLI:
    # Rendering (rollout callbacks, data collection) must be configured before MuJoCo loads.
    from lift3dvla.envs.rendering import configure_rendering

    configure_rendering()
    return LightningCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        # From the console script the arguments are sys.argv's; LightningCLI warns when given both.
        args=None if args == sys.argv[1:] else args,
        save_config_kwargs={"overwrite": True},
    )
