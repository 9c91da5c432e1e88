"""The paper's MetaWorld success rates (%), per task, for tables that put ours beside them
(Lift3D-VLA, Table "single and multi tasks metaworld"; METHOD.md)."""

from __future__ import annotations

from lift3dvla.envs.tasks import PAPER13


def _row(*values: float) -> dict[str, float]:
    return dict(zip(PAPER13, values, strict=True))


# Lift3D-VLA-dagger (CLIP), single task: the frozen GC-MAE encoder + MLP head.
SINGLE_TASK = _row(100, 92, 100, 100, 100, 100, 92, 60, 100, 56, 88, 72, 92)
# The PointNet baseline of the same table (single task).
POINTNET = _row(100, 44, 46, 100, 94, 100, 38, 32, 68, 36, 52, 14, 24)
# Lift3D-VLA, multi task (13 tasks, one policy).
MULTI_TASK = _row(100, 100, 64, 100, 100, 100, 96, 88, 100, 84, 72, 52, 84)
