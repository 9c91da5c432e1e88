"""TensorBoard views of what GC-MAE learned: visible groups, ground truth, static reconstruction and
dynamic forecast of one validation sample, as a 3D mesh summary and a 2D image."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from lightning.pytorch import Callback, LightningModule, Trainer  # noqa: E402
from lightning.pytorch.loggers import TensorBoardLogger  # noqa: E402
from lightning.pytorch.utilities import rank_zero_only  # noqa: E402

from lift3dvla.geometry import gather_groups, gather_points  # noqa: E402

# name -> RGB colour of each point set in the views
SETS = {
    "visible": (150, 150, 150),
    "ground truth": (40, 170, 60),
    "static reconstruction": (220, 50, 50),
    "dynamic forecast": (40, 90, 220),
}


def gcmae_views(pl_module: LightningModule, batch: dict) -> dict[str, np.ndarray]:
    """Point sets (in workspace units) of the first sample of ``batch``: name -> (P, 3)."""
    model = pl_module.model
    frames = model.group(batch["point_cloud"][:1], batch["next_point_cloud"][:1])
    camera = batch.get("camera_to_world")
    out = model.forward_grouped(frames, None if camera is None else camera[:1])

    def absolute(groups: torch.Tensor, index: torch.Tensor) -> np.ndarray:  # (1, T, k, 3) + centres
        return (groups + gather_points(frames.centers, index).unsqueeze(2)).reshape(-1, 3).float().cpu().numpy()

    views = {
        "visible": absolute(gather_groups(frames.neighborhoods, out.mask.visible), out.mask.visible),
        "ground truth": absolute(gather_groups(frames.neighborhoods, out.mask.masked), out.mask.masked),
    }
    if out.static_pred is not None:
        views["static reconstruction"] = absolute(out.static_pred, out.mask.masked)
    if out.dynamic_pred is not None:
        views["dynamic forecast"] = absolute(out.dynamic_pred, out.mask.visible)
    return views


def views_figure(views: dict[str, np.ndarray]) -> plt.Figure:
    """Top (x, y) and side (x, z) projections: the input with what was hidden, then the predictions
    over the faint ground truth, so no set hides another."""
    panels = [("input", ["visible", "ground truth"]), ("predictions", ["static reconstruction", "dynamic forecast"])]
    fig, axes = plt.subplots(2, 2, figsize=(9, 8), sharex=True)
    for row, (i, j, view) in enumerate([(0, 1, "top view (x, y)"), (0, 2, "side view (x, z)")]):
        for col, (title, names) in enumerate(panels):
            ax = axes[row, col]
            if col == 1 and "ground truth" in views:
                gt = views["ground truth"]
                ax.scatter(gt[:, i], gt[:, j], s=1, color=np.array(SETS["ground truth"]) / 255, alpha=0.25)
            for name in names:
                if name in views:
                    pts = views[name]
                    ax.scatter(pts[:, i], pts[:, j], s=2, color=np.array(SETS[name]) / 255, label=name)
            ax.set_title(f"{title}: {view}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            if row == 0:
                ax.legend(loc="lower left", fontsize=7, markerscale=4)
    fig.tight_layout()
    return fig


class PointCloudViews(Callback):
    """Every ``every_n_steps`` training steps (checked at validation), log the views of the first
    validation sample under ``views/`` to TensorBoard."""

    def __init__(self, every_n_steps: int = 200) -> None:
        if every_n_steps < 1:
            raise ValueError(f"every_n_steps must be >= 1, got {every_n_steps}")
        self.every_n_steps = every_n_steps
        self._last_step: int | None = None

    @rank_zero_only
    @torch.no_grad()
    def on_validation_batch_end(self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        step = trainer.global_step
        if batch_idx != 0 or trainer.sanity_checking or not isinstance(trainer.logger, TensorBoardLogger):
            return
        if self._last_step is not None and step - self._last_step < self.every_n_steps:
            return
        self._last_step = step
        views = gcmae_views(pl_module, batch)
        writer = trainer.logger.experiment
        vertices = np.concatenate(list(views.values()))
        colors = np.concatenate([np.tile(SETS[n], (len(p), 1)) for n, p in views.items()]).astype(np.uint8)
        writer.add_mesh("views/point_cloud", vertices=torch.from_numpy(vertices)[None], colors=torch.from_numpy(colors)[None], global_step=step)
        fig = views_figure(views)
        writer.add_figure("views/projections", fig, global_step=step)
        plt.close(fig)
