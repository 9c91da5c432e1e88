"""Where rollouts fail: each evaluation episode's object position beside how often each group of
policies got near it, and how far it lies from the nearest demonstration's object.

    python scripts/results_block_positions.py --task shelf-place \
        --group lift3d=docs/results/stage2/stage2-all-mean_max+cosine-shelf-place*.json \
        --group pointnet=docs/results/stage2/stage2-pointnet+cosine-shelf-place*.json

Every file of a group must score the same episodes (the same evaluation seeds). The episodes' initial
states are rebuilt from their seeds (``env.reset(seed)``, as the rollouts did); the training
demonstrations' (the fits' split: ``--val-episodes``, ``--seed``) from the first frame of each
episode's ``env_state`` in ``--data-dir``. Prints the episodes by the
groups' "near the object" rate (MetaWorld's ``near_object`` phase), then each group's rate over the
episodes whose object lies nearer or farther than ``--split`` metres from every demonstration's.

``--features RUN ...`` (policy run directories or checkpoints) also asks whether each policy's pooled
encoder feature says where the object is in those episodes: a ridge regression from the feature to the
object's table position, fitted on the training demonstrations' first frames (every 3rd of the first
15, before anything moves it; the penalty per axis chosen on held-out training episodes, as ``lift3dvla
probe`` chooses it; before 2026-12-21 one penalty by leave-one-episode-out), scored on the
evaluation episodes' first frames, the mean error in cm for the near and the far episodes. Beside it,
whether the encoder's tokens say where the object is when read by position rather than pooled: one
soft-argmax keypoint (``TokenKeypoints``) fitted on the same frames to the object's table position, on the
policy's frozen tokens, and scored on the same evaluation frames ("keypoint probe"). A RUN may also be a
stage-1 encoder export (``encoder.pt``): its feature is then the mean and max of its tokens. For a
policy with keypoints (``MLPPolicy``'s ``keypoints``), it also says where its own keypoints went: the one
nearest the object on average, its mean distance and its correlation with the object's x and y.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np
import torch

from lift3dvla.data import DemoStore
from lift3dvla.data.datamodules import split_episodes
from lift3dvla.data.store import store_path
from lift3dvla.envs import MetaWorldPointCloudEnv
from lift3dvla.evaluation.probe import ridge_predict
from lift3dvla.models.heads import TokenKeypoints

OBJECT = slice(4, 7)  # MetaWorld's observation: hand xyz, gripper, first object's xyz, ...


def near_rates(pattern: str) -> tuple[list[int], np.ndarray]:
    files = sorted(glob.glob(pattern))
    if not files:
        raise SystemExit(f"--group: no eval file matches {pattern}")
    seeds, rates = None, []
    for path in files:
        episodes = sorted(json.load(open(path))["per_episode"], key=lambda e: e["seed"])
        these = [e["seed"] for e in episodes]
        if seeds is not None and these != seeds:
            raise SystemExit(f"{path} scores other episodes than {files[0]}: every file of a group needs the same seeds")
        seeds = these
        rates.append([e["phases"].get("near_object") is not None for e in episodes])
    return seeds, np.mean(rates, axis=0)


class EncoderFeatures:
    """A stage-1 encoder read as a policy reads it (``MLPPolicy.encode`` and ``observed``: mean_max pooling)."""

    def __init__(self, path: Path) -> None:
        from lift3dvla.models import load_encoder

        self.encoder = load_encoder(path).eval()

    def encode(self, batch: dict):
        return self.encoder(batch["point_cloud"], batch["camera_to_world"])

    def observed(self, out) -> torch.Tensor:
        return out.pool("mean_max")


def encoded(policy, frames: list[dict]) -> tuple[np.ndarray, tuple[torch.Tensor, torch.Tensor]]:
    """Each frame encoded once: the feature the head reads of it (F, C; without the state), and the
    encoder's output tokens (F, T, D) with their positions in the world frame (F, T, 3)."""
    observed, tokens, positions = [], [], []
    workspace = policy.encoder.workspace
    with torch.no_grad():
        for i in range(0, len(frames), 32):
            chunk = frames[i : i + 32]
            out = policy.encode({key: torch.from_numpy(np.stack([f[key] for f in chunk])).float() for key in ("point_cloud", "camera_to_world")})
            observed.append(policy.observed(out))
            tokens.append(out.tokens)
            positions.append(out.positions * workspace.scale + workspace.center)
    return torch.cat(observed).numpy(), (torch.cat(tokens), torch.cat(positions))


def keypoint_probe_errors(train: tuple[torch.Tensor, torch.Tensor], train_y: np.ndarray, test: tuple[torch.Tensor, torch.Tensor],
                          test_y: np.ndarray, steps: int = 500) -> np.ndarray:
    """Per test row, the table-plane distance between ``test_y`` and one soft-argmax keypoint of the frozen
    tokens whose score was fitted (full-batch Adam, ``steps`` steps) to put it at ``train_y``."""
    torch.manual_seed(0)
    keypoint = TokenKeypoints(train[0].shape[-1], 1)
    optimizer = torch.optim.Adam(keypoint.parameters(), lr=1e-2)
    target = torch.from_numpy(train_y).float()
    for _ in range(steps):
        loss = (keypoint(*train)[:, :2] - target).square().sum(1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return (keypoint(*test)[:, :2] - torch.from_numpy(test_y).float()).norm(dim=1).numpy()


def nearest_keypoint(policy, frame_tokens: tuple[torch.Tensor, torch.Tensor], objects: np.ndarray) -> str:
    """Where a policy's own keypoints lie on frames of ``frame_tokens`` (their tokens and positions, from
    ``encoded``): the one nearest ``objects`` (E, 3) on average."""
    tokens, positions = frame_tokens
    with torch.no_grad():
        # world frame, as the positions; each keypoint's position first, then (keypoint_features) its mean token
        keypoints = policy.keypoints(tokens, positions).view(len(tokens), policy.keypoints.num_keypoints, -1)[..., :3].numpy()
    distance = np.linalg.norm(keypoints - objects[:, None], axis=-1).mean(0)
    k = int(distance.argmin())
    corr = [np.corrcoef(keypoints[:, k, axis], objects[:, axis])[0, 1] for axis in (0, 1)]
    return (f"its nearest keypoint ({k} of {keypoints.shape[1]}) lies {100 * distance[k]:.1f} cm from the object on average, "
            f"correlation with its x {corr[0]:+.2f}, y {corr[1]:+.2f}; temperature {policy.keypoints.log_temperature.exp().item():.3f}")


def ridge_errors(train_x: np.ndarray, train_y: np.ndarray, groups: np.ndarray, test_x: np.ndarray, test_y: np.ndarray) -> np.ndarray:
    """Per test row, the distance between the feature probe's ridge prediction (``ridge_predict``: the
    penalty per column, chosen on held-out training episodes) and ``test_y``."""
    return np.linalg.norm(ridge_predict(train_x, train_y, test_x, groups)[0] - test_y, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--group", action="append", required=True, metavar="NAME=GLOB", help="eval files of one kind of policy")
    parser.add_argument("--data-dir", default="runs/data/paper13")
    parser.add_argument("--val-episodes", type=float, default=0.1, help="as the fits' DataModule (the CPU presets: 0.1)")
    parser.add_argument("--seed", type=int, default=0, help="the fits' episode split seed")
    parser.add_argument("--features", nargs="*", default=[], metavar="RUN", help="policy runs or checkpoints to probe")
    parser.add_argument("--split", type=float, default=0.02, help="metres from the nearest demonstration object (default 0.02)")
    args = parser.parse_args()
    groups = dict(g.split("=", 1) for g in args.group)
    rates, seeds = {}, None
    for name, pattern in groups.items():
        these, rates[name] = near_rates(pattern)
        if seeds is not None and these != seeds:
            raise SystemExit(f"--group {name} scores other episodes than the first group")
        seeds = these
    env = MetaWorldPointCloudEnv(args.task)
    objects, first_frames = [], []
    for seed in seeds:
        first_frames.append(env.reset(seed=seed)[0])
        objects.append(env.last_raw_obs[OBJECT].copy())
    env.close()
    store = DemoStore.open(store_path(args.data_dir, args.task))
    train, _ = split_episodes(store.num_episodes, args.val_episodes, args.seed, args.task)
    demos = np.array([store.read("env_state", store.episode_slice(e).start)[OBJECT] for e in train])
    pose = np.asarray(store.attrs["camera"]["camera_to_world"], dtype=np.float32)
    demo_frames = [(e, t) for e in train for t in range(store.episode_slice(e).start, store.episode_slice(e).start + 15, 3)]
    objects = np.array(objects)
    nearest = np.linalg.norm(objects[:, None, :2] - demos[None, :, :2], axis=-1).min(1)  # on the table plane
    names = list(rates)
    print("| episode seed | object x | object y | nearest training object (m) | " + " | ".join(f"near: {n}" for n in names) + " |")
    print("|---|---|---|---|" + "---|" * len(names))
    for i in np.argsort(rates[names[0]], kind="stable"):
        print(f"| {seeds[i]} | {objects[i, 0]:+.3f} | {objects[i, 1]:.3f} | {nearest[i]:.3f} | " + " | ".join(f"{rates[n][i]:.2f}" for n in names) + " |")
    far = nearest > args.split
    print(f"\nobjects farther than {args.split} m from every demonstration's: {far.sum()} of {len(far)} episodes")
    for n in names:
        correlation = (f"{np.corrcoef(rates[n], nearest)[0, 1]:+.2f}" if rates[n].std() > 0
                       else "none (the same rate in every episode)")
        print(f"- {n}: near the object in {rates[n][~far].mean():.0%} of the rest, {rates[n][far].mean():.0%} of those; "
              f"correlation of the rate with the distance {correlation}")
    if args.features:
        from lift3dvla.evaluation import load_policy, run_checkpoint

        torch.set_num_threads(1)
        frames = [{"point_cloud": store.read("point_cloud", t), "camera_to_world": pose} for _, t in demo_frames]
        positions = np.array([store.read("env_state", t)[OBJECT][:2] for _, t in demo_frames])
        episode_of = np.array([e for e, _ in demo_frames])
        notes = []
        print("\n| policy | object position error from its features (cm): near | far | all | keypoint probe: near | far | all |\n"
              "|---|---|---|---|---|---|---|")
        for run in args.features:
            path = run_checkpoint(run)
            policy = EncoderFeatures(path) if path.suffix == ".pt" else load_policy(path).eval()
            (train_x, train_tokens), (test_x, test_tokens) = encoded(policy, frames), encoded(policy, first_frames)
            errors = 100 * ridge_errors(train_x, positions, episode_of, test_x, objects[:, :2])
            probe = 100 * keypoint_probe_errors(train_tokens, positions, test_tokens, objects[:, :2])
            cells = [f"{e[~far].mean():.2f} | {e[far].mean():.2f} | {e.mean():.2f}" for e in (errors, probe)]
            print(f"| {Path(run).name} | {cells[0]} | {cells[1]} |", flush=True)
            if getattr(policy, "keypoints", None) is not None:
                notes.append(f"- {Path(run).name}: {nearest_keypoint(policy, test_tokens, objects)}")
        print("\n".join(notes))
    print(f"training demonstrations' object x: {np.array2string(np.sort(demos[:, 0]), precision=3)}")


if __name__ == "__main__":
    main()
