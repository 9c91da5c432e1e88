"""Point-cloud augmentation for policy training: the whole scene moved and scaled, points jittered,
their order shuffled.

A random translation (uniform in [-shift, shift] metres per axis) and scale (uniform in
[1 - scale, 1 + scale], about the cloud's centroid) move the cloud and, alike, the end-effector
position in the state and the displacement in the action, so the item stays a consistent
demonstration of the same behaviour elsewhere in the workspace; jitter adds Gaussian noise of std
``jitter`` metres to each point. The layout is MetaWorld's: state[:3] is the end-effector position and
action[..., :3] its commanded displacement, both in the cloud's (world) frame.

Shuffling permutes each cloud's points. The stores keep a frame's points in one order, and the lifted
encoder's tokenizer starts its FPS at the first point, so without it every epoch shows the encoder the
same groups of each frame, and a lifted policy learns them by heart: reordering a held-out frame's
points moved its actions by 30% of its validation error, where in closed loop every frame is a fresh
sample of the scene (docs/results.md, "Stage 2: the same cloud, other groups"). PointNet's max-pool
is order-invariant: shuffling changes nothing for it.
"""

from __future__ import annotations

import torch


def check_augmentation(shift: float, scale: float, jitter: float) -> None:
    """One-line errors naming the field and its range, for the DataModule's ``augment_*``."""
    for name, value, limit in (("augment_shift", shift, 0.2), ("augment_scale", scale, 0.5), ("augment_jitter", jitter, 0.05)):
        if not 0.0 <= value <= limit:
            raise ValueError(f"{name} must be in [0, {limit}] (0: off), got {value}")


def augment_scene(
    batch: dict, shift: float, scale: float, jitter: float, *, shuffle: bool = False, generator: torch.Generator | None = None
) -> dict:
    """A new batch with ``point_cloud`` (B, N, 3), ``state`` (B, S) and ``action`` (B, H, A) moved
    together, and with ``shuffle`` each cloud's points in a random order; other entries shared. All
    off: the batch itself."""
    if not (shift or scale or jitter or shuffle):
        return batch
    points = batch["point_cloud"].float()
    (b, n, _), device = points.shape, points.device
    if shuffle:
        order = torch.rand(b, n, generator=generator, device=device).argsort(dim=1)
        points = points.gather(1, order[..., None].expand(-1, -1, 3))

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator, device=device) * 2 - 1

    offset = uniform(b, 1, 3) * shift
    factor = 1 + uniform(b, 1, 1) * scale
    centre = points.mean(1, keepdim=True)
    moved = (points - centre) * factor + centre + offset if shift or scale else points
    if jitter:
        moved = moved + torch.randn(moved.shape, generator=generator, device=device) * jitter
    out = {**batch, "point_cloud": moved}
    if "state" in batch and batch["state"].shape[-1] >= 3 and (shift or scale):
        state = batch["state"].float().clone()
        state[:, :3] = (state[:, :3] - centre[:, 0]) * factor[:, 0] + centre[:, 0] + offset[:, 0]
        out["state"] = state
    if "action" in batch and batch["action"].shape[-1] >= 3 and scale:
        action = batch["action"].float().clone()
        action[..., :3] = action[..., :3] * factor
        out["action"] = action
    return out
