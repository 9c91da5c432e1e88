"""Log a linear probe of the encoder's features at every validation (``lift3dvla.evaluation.probe``)."""

from __future__ import annotations

import logging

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

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.sanity_checking or not self.stores:
            return
        datamodule = trainer.datamodule
        self.last = run_probe(
            pl_module.encoder, self.stores, self.targets, datamodule.val_episodes, datamodule.seed, self.stride, self.max_episodes
        )
        metrics = {f"probe/{feature}/{target}": value for feature, row in self.last.summary().items() for target, value in row.items()}
        pl_module.log_dict(metrics, sync_dist=True)
        log.info("feature probe: %s", ", ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
