"""Log a linear probe of the encoder's features at the start of training and at every validation
(``lift3dvla.evaluation.probe``)."""

from __future__ import annotations

import logging

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_warn

from lift3dvla.data.store import DemoStore, store_path
from lift3dvla.envs.tasks import resolve_tasks
from lift3dvla.evaluation.probe import PROBE_TARGETS, ProbeResult, check_env_state, check_targets, run_probe

log = logging.getLogger(__name__)


class FeatureProbe(Callback):
    """After each validation, ``probe/<feature>/<target>``: the R^2 (mean over tasks and axes) of a
    ridge regression from the frozen features of ``pl_module.encoder`` to the target positions,
    fitted on training episodes, scored on the held-out ones of the DataModule's own split (the
    episodes validation uses). A sweep can take one as its objective (e.g. ``probe/mean/object``).
    The same probe of the weights training starts from is logged at step 0 (not on a resumed fit), so
    each curve starts at what the untrained encoder reads: the reference pretraining has to beat.

    Args:
        tasks: the tasks probed, each on its own store (None: the first ``max_tasks`` of the
            DataModule's, so a preset works on whatever data it is pointed at).
        max_tasks: how many of the DataModule's tasks ``tasks=None`` probes (None: all).
        targets: among ``PROBE_TARGETS`` (hand, object, goal).
        stride: every n-th frame of an episode, to keep the probe to seconds.
        max_episodes: the first n episodes per task (None: all).
    """

    def __init__(
        self,
        tasks: list[str] | str | None = None,
        max_tasks: int | None = 2,
        targets: list[str] = list(PROBE_TARGETS),
        stride: int = 4,
        max_episodes: int | None = None,
    ) -> None:
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if max_tasks is not None and max_tasks < 1:
            raise ValueError(f"max_tasks must be >= 1 or None, got {max_tasks}")
        self.tasks = resolve_tasks(tasks) if tasks is not None else None
        self.targets = check_targets(list(targets))
        self.max_tasks, self.stride, self.max_episodes = max_tasks, stride, max_episodes
        self.stores: list[DemoStore] = []
        self.start: ProbeResult | None = None  # the probe at step 0
        self.last: ProbeResult | None = None

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        datamodule = trainer.datamodule
        if datamodule is None or not hasattr(datamodule, "data_dir"):
            raise ValueError("FeatureProbe needs a demonstration DataModule (data_dir, tasks, val_episodes, seed)")
        tasks = self.tasks or list(datamodule.tasks)[: self.max_tasks]
        missing = [task for task in tasks if not store_path(datamodule.data_dir, task).exists()]
        if missing:
            raise ValueError(f"FeatureProbe tasks {', '.join(missing)} are not in {datamodule.data_dir}")
        self.stores = [DemoStore.open(store_path(datamodule.data_dir, task)) for task in tasks]
        try:
            check_env_state(self.stores)
        except ValueError as error:  # old stores still pretrain; only the probe is off
            rank_zero_warn(f"FeatureProbe is off: {error}")
            self.stores = []

    def _probe(self, trainer: Trainer, pl_module: LightningModule) -> tuple[ProbeResult, dict[str, float]]:
        datamodule = trainer.datamodule
        result = run_probe(
            pl_module.encoder, self.stores, self.targets, datamodule.val_episodes, datamodule.seed, self.stride, self.max_episodes
        )
        metrics = {f"probe/{feature}/{target}": value for feature, row in result.summary().items() for target, value in row.items()}
        log.info("feature probe at step %d: %s", trainer.global_step, ", ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
        return result, metrics

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.stores or trainer.global_step > 0 or not trainer.is_global_zero:
            return
        device = pl_module.device
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):  # training draws as without it
            self.start, metrics = self._probe(trainer, pl_module)
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=0)

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.sanity_checking or not self.stores:
            return
        self.last, metrics = self._probe(trainer, pl_module)
        pl_module.log_dict(metrics, sync_dist=True)
