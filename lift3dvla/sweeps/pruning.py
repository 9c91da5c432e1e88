"""Optuna pruning inside a sweep's trial subprocess: optuna-integration's Lightning callback,
re-attached to the runner's trial through the shared storage."""

from __future__ import annotations

import os

import optuna
from lightning.pytorch import LightningModule, Trainer
from optuna_integration import PyTorchLightningPruningCallback


class OptunaPruning(PyTorchLightningPruningCallback):
    """Report ``monitor`` to trial ``trial_id`` of ``study_name`` in ``storage`` (default: the URL in
    $LIFT3DVLA_SWEEP_STORAGE, so a password stays out of argv and logs) and stop the fit when the
    study's pruner (rebuilt from the sweep stored with the study) says so.

    The metric is reported whenever it is new, at validation end or at train-epoch end, so
    ``rollout/success_mean`` (logged by RolloutEvaluation after the epoch's validation) is reported
    at the epoch its rollouts ran. A pruned trial is marked (user attr ``pruned_at_epoch``) before
    ``optuna.TrialPruned`` ends the process, so the runner records it as pruned, not failed.
    """

    def __init__(self, study_name: str, trial_id: int, monitor: str, storage: str | None = None) -> None:
        from lift3dvla.sweeps.stages import STORAGE_ENV
        from lift3dvla.sweeps.storage import build_pruner

        storage = storage or os.environ.get(STORAGE_ENV)
        if not storage:
            raise ValueError(f"OptunaPruning needs `storage` or ${STORAGE_ENV} (lift3dvla sweep sets it)")
        study = optuna.load_study(study_name=study_name, storage=storage, sampler=optuna.samplers.RandomSampler())
        study.pruner = build_pruner(study.user_attrs.get("definition", {}).get("pruner"))
        super().__init__(optuna.trial.Trial(study, trial_id), monitor)
        self._last, self._epochs = None, set()

    def _report_if_new(self, trainer: Trainer, pl_module: LightningModule) -> None:
        value = trainer.callback_metrics.get(self.monitor)
        epoch = pl_module.current_epoch
        if value is None or value is self._last or epoch in self._epochs or trainer.sanity_checking:
            return
        self._last = value
        self._epochs.add(epoch)
        try:
            super().on_validation_end(trainer, pl_module)
        except optuna.TrialPruned:
            self._trial.set_user_attr("pruned_at_epoch", epoch)
            raise

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._report_if_new(trainer, pl_module)

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._report_if_new(trainer, pl_module)
