"""Success rates in MetaWorld during training: rollouts of the current weights in worker processes."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.loggers import TensorBoardLogger

from lift3dvla.evaluation import evaluate, summarize
from lift3dvla.evaluation.video import add_gif_summary

log = logging.getLogger(__name__)


class RolloutEvaluation(Callback):
    """Every ``every_n_epochs`` epochs, ``episodes`` rollouts per task on evaluation seeds (disjoint from
    the demonstrations'), at most ``max_steps`` steps, success at any step (Lift3D's protocol).

    Logs ``rollout/success/<task>`` and ``rollout/success_mean`` (monitor it with ModelCheckpoint or an
    Optuna pruner), ``rollout/best_success_mean`` with ``rollout/best_epoch``, and the first episode
    of the first task as a TensorBoard video. Rollouts run in ``workers`` processes on a snapshot of
    the current weights; every rank computes the same result (rank 0's weights equal the others').

    tasks: None takes the policy's training tasks.
    """

    def __init__(
        self,
        every_n_epochs: int = 5,
        episodes: int = 25,
        tasks: list[str] | None = None,
        seed: int = 0,
        max_steps: int = 200,
        workers: int = 2,
        video: bool = True,
        run_at_fit_end: bool = True,
    ) -> None:
        if every_n_epochs < 1 or episodes < 1 or workers < 0:
            raise ValueError(f"every_n_epochs and episodes must be >= 1, workers >= 0; got {every_n_epochs}, {episodes}, {workers}")
        self.every_n_epochs, self.episodes, self.tasks, self.seed = every_n_epochs, episodes, tasks, seed
        self.max_steps, self.workers, self.video, self.run_at_fit_end = max_steps, workers, video, run_at_fit_end
        self.best: float | None = None
        self.best_epoch: int | None = None
        self._last_step: int | None = None

    def state_dict(self) -> dict:
        return {"best": self.best, "best_epoch": self.best_epoch}

    def load_state_dict(self, state_dict: dict) -> None:
        self.best, self.best_epoch = state_dict["best"], state_dict["best_epoch"]

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if (trainer.current_epoch + 1) % self.every_n_epochs == 0:
            self.run(trainer, pl_module)

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        # Not again when the last epoch's rollouts already saw these weights.
        if self.run_at_fit_end and self._last_step != trainer.global_step:
            self.run(trainer, pl_module)

    def run(self, trainer: Trainer, pl_module: LightningModule) -> dict:
        tasks = self.tasks or list(getattr(getattr(pl_module, "policy", None), "trained_tasks", None) or [])
        if not tasks:
            raise ValueError("RolloutEvaluation needs `tasks`, or a policy that records its training tasks")
        self._last_step = trainer.global_step
        with tempfile.TemporaryDirectory() as tmp:
            snapshot = Path(tmp) / "policy.ckpt"
            trainer.save_checkpoint(snapshot, weights_only=True)
            results = evaluate(str(snapshot), tasks, [self.seed], self.episodes, self.workers, self.max_steps,
                               record_first=self.video, progress=trainer.is_global_zero)
        summary = summarize(results, [self.seed], self.episodes)
        mean = summary["overall"]["success_rate"]
        if self.best is None or mean > self.best:
            self.best, self.best_epoch = mean, trainer.current_epoch
        metrics = {f"rollout/success/{t}": v["success_rate"] for t, v in summary["per_task"].items()}
        metrics.update({"rollout/success_mean": mean, "rollout/best_success_mean": self.best, "rollout/best_epoch": float(self.best_epoch)})
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=trainer.global_step)
        # Also in callback_metrics, so ModelCheckpoint / early stopping / Optuna can monitor them.
        trainer.callback_metrics.update({k: torch.tensor(v) for k, v in metrics.items()})
        log.info("rollouts at epoch %d: success %.3f (best %.3f at epoch %d)", trainer.current_epoch, mean, self.best, self.best_epoch)
        recorded = next((r for r in results if r.frames), None)
        if recorded is not None and isinstance(trainer.logger, TensorBoardLogger) and trainer.is_global_zero:
            add_gif_summary(trainer.logger.experiment, f"rollout/video/{recorded.task}", recorded.frames, trainer.global_step)
        return summary

