"""The feature probe of an encoder fed a random subset of its tokens, as GC-MAE pretrains it.

    python scripts/probe_visible_subsets.py --encoder runs/sweeps/mask_ratio-cpu-screen/trial_5/pretrain/checkpoints/encoder.pt \
        --keep 0.4 [--subsets 5] [--data-dir runs/data/paper13] [--tasks hand-insert,shelf-place] [--stride 4]

GC-MAE's encoder sees only the visible tokens (mask ratio 0.6: 40%), the probe all of them. Here each
frame's features (mean, max, mean_max of the tokens; the CLS token) are averaged over ``--subsets``
random subsets of ``--keep`` of the tokens, each encoded on its own, then probed as ``lift3dvla probe``
probes (the same episodes, frames and ridge). ``--encoder fresh`` (with ``--fresh-seed``) is the
untrained CPU encoder. Prints the probe's table and one JSON line last (docs/results.md, "Against its
own start").
"""

from __future__ import annotations

import argparse
import json

import torch
from torch import nn

from lift3dvla.data.store import DemoStore, store_path
from lift3dvla.envs.tasks import resolve_tasks
from lift3dvla.evaluation.loading import load_encoder
from lift3dvla.evaluation.probe import run_probe
from lift3dvla.geometry import gather_points
from lift3dvla.models import LiftedPointEncoder

POOLINGS = ("encoder", "mean", "max", "mean_max")  # what the probe reads (its "pooled" is "encoder")


class Averaged:
    """Pooled features already computed, answering ``pool`` as an EncoderOutput does."""

    def __init__(self, features: dict[str, torch.Tensor]) -> None:
        self.features = features

    def pool(self, pooling: str) -> torch.Tensor:
        return self.features[pooling]


class VisibleSubsets(nn.Module):
    """``encoder`` on random subsets of ``keep`` of each frame's tokens, its pooled features averaged over ``subsets`` draws."""

    def __init__(self, encoder: LiftedPointEncoder, keep: float, subsets: int, seed: int = 0) -> None:
        super().__init__()
        self.encoder, self.keep, self.subsets = encoder, keep, subsets
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, points: torch.Tensor, camera_to_world: torch.Tensor) -> Averaged:
        encoder = self.encoder
        tokens, centers, _ = encoder.tokenizer(encoder.normalize_points(points))
        positions = encoder.lifted_positions(centers, camera_to_world)
        count = max(1, round(self.keep * tokens.shape[1]))
        features = {name: 0.0 for name in POOLINGS}
        for _ in range(self.subsets):
            visible = torch.rand(tokens.shape[:2], generator=self.generator).argsort(1)[:, :count]
            out = encoder.encode_tokens(gather_points(tokens, visible), gather_points(positions, visible))
            for name in POOLINGS:
                features[name] = features[name] + out.pool(name) / self.subsets
        return Averaged(features)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encoder", required=True, help="encoder.pt, a GC-MAE or policy checkpoint, or 'fresh'")
    parser.add_argument("--keep", type=float, required=True, help="fraction of the tokens each subset keeps, in (0, 1]")
    parser.add_argument("--subsets", type=int, default=5)
    parser.add_argument("--data-dir", default="runs/data/paper13")
    parser.add_argument("--tasks", default="hand-insert,shelf-place")
    parser.add_argument("--stride", type=int, default=4, help="every n-th frame (the FeatureProbe's 4)")
    parser.add_argument("--fresh-seed", type=int, default=0)
    args = parser.parse_args()
    if not 0 < args.keep <= 1:
        parser.error(f"--keep must be in (0, 1], got {args.keep}")
    if args.subsets < 1:
        parser.error(f"--subsets must be >= 1, got {args.subsets}")
    torch.set_num_threads(1)
    if args.encoder == "fresh":
        torch.manual_seed(args.fresh_seed)
        encoder = LiftedPointEncoder().eval()
    else:
        encoder = load_encoder(args.encoder)
    stores = [DemoStore.open(store_path(args.data_dir, task)) for task in resolve_tasks(args.tasks)]
    result = run_probe(VisibleSubsets(encoder, args.keep, args.subsets), stores, stride=args.stride)
    print(result.table())
    print(json.dumps({"encoder": args.encoder, "keep": args.keep, "subsets": args.subsets, "mean": result.summary()}))


if __name__ == "__main__":
    main()
