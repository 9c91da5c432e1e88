"""Feature probes: how much of the scene's state a frozen encoder's features carry, read linearly.

A ridge regression from frozen per-frame features to positions recorded by the simulator
(``data/env_state``: MetaWorld's full observation) is fitted on training episodes and scored by R^2 on
held-out episodes. Minutes on a CPU, against hours of rollouts: a cheap screen for representations.

Features, each by name: "pooled" (the encoder's own pooling: the ViT's CLS token, PointNet's
max-pool), "mean", "max" and "mean_max" (the policy's ``pooling`` options of the same names, over
the output tokens). Targets: slices of the 39-D MetaWorld observation (``PROBE_TARGETS``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from torch import nn

from lift3dvla.data.datamodules import split_episodes
from lift3dvla.data.store import DemoStore
from lift3dvla.models.encoder import Pooling

# name -> the entries of MetaWorld's observation vector (lift3dvla.envs.metaworld_env.ENV_STATE_DIM).
PROBE_TARGETS: dict[str, slice] = {
    "hand": slice(0, 3),  # end-effector position
    "object": slice(4, 7),  # the first object's position
    "goal": slice(36, 39),  # the goal position
}
# probe feature -> the EncoderOutput.pool pooling it reads (the policy's ``pooling`` names)
FEATURES: dict[str, Pooling] = {"pooled": "encoder", "mean": "mean", "max": "max", "mean_max": "mean_max"}
AXES = ("x", "y", "z")
RIDGE_ALPHAS = tuple(10.0**k for k in range(-3, 5))


def check_targets(targets: list[str] | tuple[str, ...]) -> list[str]:
    unknown = [t for t in targets if t not in PROBE_TARGETS]
    if unknown or not targets:
        raise ValueError(f"probe targets must be among {', '.join(PROBE_TARGETS)}, got {', '.join(targets) or 'none'}")
    return list(targets)


def check_env_state(stores: list[DemoStore]) -> None:
    """Refuse stores collected before ``env_state`` was recorded, naming them and the remedy."""
    without = [store for store in stores if "env_state" not in store.array_names]
    if without:
        names = ", ".join(str(store.path) for store in without)
        command = without[0].attrs.get("collection", {}).get("command", "lift3dvla collect ...")
        raise ValueError(
            f"these stores hold no data/env_state (collected before it was recorded): {names}; "
            f"re-collect them into a new directory (e.g. {command} with another --out)"
        )


def probe_frames(store: DemoStore, episodes: list[int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``stride``-th frame of the given episodes. -> (frame indices (F,), episode of each (F,))."""
    parts = [np.arange(store.episode_slice(e).start, store.episode_slice(e).stop, stride) for e in episodes]
    if not parts:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(parts), np.repeat(np.asarray(episodes, dtype=np.int64), [len(p) for p in parts])


@torch.no_grad()
def encode_frames(encoder: nn.Module, store: DemoStore, frames: np.ndarray, batch_size: int = 64) -> dict[str, np.ndarray]:
    """Frozen features of the given frames: name -> (F, D) float64."""
    was_training = encoder.training
    encoder.eval()
    device = next(encoder.parameters()).device
    pose = torch.tensor(store.attrs["camera"]["camera_to_world"], dtype=torch.float32, device=device)
    out: dict[str, list[torch.Tensor]] = {name: [] for name in FEATURES}
    try:
        for start in range(0, len(frames), batch_size):
            points = torch.from_numpy(store.read("point_cloud", frames[start : start + batch_size])).float().to(device)
            encoded = encoder(points, pose.expand(len(points), 4, 4))
            for name, pooling in FEATURES.items():
                out[name].append(encoded.pool(pooling))
    finally:
        encoder.train(was_training)
    return {name: torch.cat(values).double().cpu().numpy() for name, values in out.items()}


def _standardize(train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    mean, std = train.mean(0), train.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    return [(x - mean) / std for x in (train, *others)]


def _ridge(x: np.ndarray, y: np.ndarray, alphas: tuple[float, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Weights and intercept of ridge regression on standardised x (penalty alpha * n * |w|^2), one
    pair per alpha; the Gram matrix is formed once for all of them."""
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc = x - x_mean
    fits = []
    # One BLAS thread: these matrices are small, and OpenBLAS's threads spin while a training process
    # holds the cores (measured beside a fit: 2.2 s a call with two threads, 0.03 s with one).
    with threadpool_limits(1, user_api="blas"):
        gram, moment = xc.T @ xc, xc.T @ (y - y_mean)
        for alpha in alphas:
            weights = np.linalg.solve(gram + alpha * len(x) * np.eye(x.shape[1]), moment)
            fits.append((weights, y_mean - x_mean @ weights))
    return fits


def r2_score(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """Per column 1 - SSE / SST around the true values' own mean; NaN where the target is constant."""
    sst = ((y_true - y_true.mean(0)) ** 2).sum(0)
    sse = ((y_true - y_pred) ** 2).sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sst > 1e-12 * len(y_true), 1 - sse / sst, np.nan)


def ridge_predict(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    groups: np.ndarray | None = None,
    alphas: tuple[float, ...] = RIDGE_ALPHAS,
) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression fitted on the training rows, its predictions for the test rows.

    The penalty is chosen per target column among ``alphas`` on a held-out quarter of the training
    ``groups`` (episodes: neighbouring frames of one episode are near copies, so rows would leak), then
    refitted on all training rows. Per column, because one penalty for all of them is set by the
    columns the features cannot read: a goal no point shows wants a strong one, and the hand's R^2 pays
    for it (measured on a GC-MAE encoder: hand 0.89 with one penalty, 0.95 with its own).
    -> (predictions (test rows, columns), chosen alpha per column).
    """
    x_train, x_test = _standardize(x_train, x_test)
    groups = np.arange(len(x_train)) if groups is None else np.asarray(groups)
    unique = np.unique(groups)
    held = unique[np.random.default_rng(0).permutation(len(unique))[: max(1, len(unique) // 4)]]
    inner_val = np.isin(groups, held)
    chosen = np.zeros(y_train.shape[1], dtype=np.int64)
    if 0 < inner_val.sum() < len(groups):
        scores = np.stack([r2_score(y_train[inner_val], x_train[inner_val] @ w + b)
                           for w, b in _ridge(x_train[~inner_val], y_train[~inner_val], alphas)])  # (alphas, columns)
        chosen = np.where(np.isfinite(scores), scores, -np.inf).argmax(0)
    fits = _ridge(x_train, y_train, alphas)
    weights = np.stack([fits[a][0][:, c] for c, a in enumerate(chosen)], 1)
    bias = np.array([fits[a][1][c] for c, a in enumerate(chosen)])
    return x_test @ weights + bias, np.asarray(alphas)[chosen]


def ridge_probe(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_test: np.ndarray,
    y_test: np.ndarray,
    groups: np.ndarray | None = None,
    alphas: tuple[float, ...] = RIDGE_ALPHAS,
) -> tuple[np.ndarray, np.ndarray]:
    """``ridge_predict``'s R^2 per target column on the test rows -> (R^2 per column, chosen alpha per column)."""
    predictions, chosen = ridge_predict(x_train, y_train, x_test, groups, alphas)
    return r2_score(y_test, predictions), chosen


@dataclass
class ProbeResult:
    """R^2 on held-out episodes: r2[task][feature][target] -> per-axis list (NaN: an axis that barely
    varies over the held-out frames, e.g. the height of a goal on the table)."""

    r2: dict[str, dict[str, dict[str, list[float]]]] = field(default_factory=dict)
    frames: dict[str, dict[str, int]] = field(default_factory=dict)

    def mean(self, feature: str, target: str) -> float:
        """Mean over tasks and axes (NaN axes left out)."""
        values = [v for task in self.r2.values() for v in task[feature][target]]
        finite = [v for v in values if np.isfinite(v)]
        return float(np.mean(finite)) if finite else float("nan")

    def summary(self) -> dict[str, dict[str, float]]:
        """feature -> target -> mean R^2 over tasks and axes."""
        features = next(iter(self.r2.values())).keys() if self.r2 else ()
        targets = next(iter(next(iter(self.r2.values())).values())).keys() if self.r2 else ()
        return {f: {t: self.mean(f, t) for t in targets} for f in features}

    def table(self) -> str:
        """Per task, feature and target: R^2 of x, y, z and their mean; then the means over tasks."""
        lines = [f"{'task':<18} {'feature':<8} {'target':<7} {'x':>7} {'y':>7} {'z':>7} {'mean':>7}"]
        for task, features in self.r2.items():
            for feature, targets in features.items():
                for target, axes in targets.items():
                    finite = [v for v in axes if np.isfinite(v)]
                    mean = np.mean(finite) if finite else float("nan")
                    lines.append(f"{task:<18} {feature:<8} {target:<7} " + " ".join(f"{v:7.3f}" for v in (*axes, mean)))
        for feature, targets in self.summary().items():
            lines.append(f"{'(mean)':<18} {feature:<8} " + "  ".join(f"{t}={v:.3f}" for t, v in targets.items()))
        return "\n".join(lines)


def run_probe(
    encoder: nn.Module,
    stores: list[DemoStore],
    targets: list[str] | tuple[str, ...] = tuple(PROBE_TARGETS),
    val_episodes: float = 0.2,
    seed: int = 0,
    stride: int = 2,
    max_episodes: int | None = None,
    batch_size: int = 64,
    min_std: float = 0.005,
) -> ProbeResult:
    """Probe ``encoder`` on each store separately (objects differ between tasks).

    An axis whose held-out values vary by less than ``min_std`` (metres, standard deviation) gets NaN
    and is left out of the means: R^2 of a near-constant target measures noise.

    Episodes are split as the DataModules split them (``split_episodes`` with the same
    ``val_episodes`` and ``seed``), so with the GC-MAE preset's split the held-out episodes are the
    ones pretraining validated on and never trained on.
    """
    targets = check_targets(list(targets))
    check_env_state(stores)
    result = ProbeResult()
    for store in stores:
        count = min(store.num_episodes, max_episodes or store.num_episodes)
        train_eps, test_eps = split_episodes(count, val_episodes, seed, store.task)
        if not train_eps or not test_eps:
            raise ValueError(f"{store.path}: {count} episodes cannot be split into training and held-out ones (need >= 2)")
        splits = {}
        for name, episodes in (("train", train_eps), ("test", test_eps)):
            frames, owner = probe_frames(store, episodes, stride)
            splits[name] = (encode_frames(encoder, store, frames, batch_size), store.read("env_state", frames).astype(np.float64), owner)
        (f_train, s_train, g_train), (f_test, s_test, _) = splits["train"], splits["test"]
        y_train = np.concatenate([s_train[:, PROBE_TARGETS[t]] for t in targets], 1)
        y_test = np.concatenate([s_test[:, PROBE_TARGETS[t]] for t in targets], 1)
        per_feature = {}
        for feature, x_train in f_train.items():
            r2, _ = ridge_probe(x_train, y_train, f_test[feature], y_test, g_train)
            r2 = np.where(y_test.std(0) >= min_std, r2, np.nan)
            per_feature[feature] = {t: r2[3 * i : 3 * i + 3].tolist() for i, t in enumerate(targets)}
        result.r2[store.task] = per_feature
        result.frames[store.task] = {"train": len(y_train), "test": len(y_test)}
    return result
