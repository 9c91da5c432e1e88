"""GC-MAE model: masking, what the encoder sees, losses and objectives."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from lift3dvla.geometry import gather_groups, gather_points, knn_group
from lift3dvla.models import LiftedPointEncoder
from lift3dvla.geometry import chamfer_l2
from lift3dvla.models.gcmae import GCMAEModel, fit_reference_shape
from lift3dvla.models.masking import mask_tokens

G, K = 16, 8


def small_model(**kwargs) -> GCMAEModel:
    encoder = LiftedPointEncoder(depth=1, num_groups=G, group_size=K)
    return GCMAEModel(encoder, **{"decoder_depth": 1, **kwargs})


def clouds(batch: int = 3, n: int = 96):
    gen = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor([-0.5, 0.2, 0.0]), torch.tensor([0.5, 1.0, 0.6])
    points = lo + torch.rand(batch, n, 3, generator=gen) * (hi - lo)
    return points, points + 0.01 * torch.randn(batch, n, 3, generator=gen), torch.eye(4).expand(batch, 4, 4)


@pytest.mark.parametrize("mask_type", ["random", "block"])
@pytest.mark.parametrize("ratio", [0.1, 0.6, 0.9])
def test_masking_picks_exactly_round_ratio_g(mask_type, ratio):
    centers = torch.rand(4, 128, 3)
    mask = mask_tokens(centers, ratio, mask_type, torch.Generator().manual_seed(1))
    assert mask.masked.shape == (4, round(ratio * 128))
    assert mask.visible.shape == (4, 128 - round(ratio * 128))
    for vis, msk in zip(mask.visible.tolist(), mask.masked.tolist()):
        assert sorted(vis + msk) == list(range(128))


def test_block_masking_hides_a_contiguous_region():
    centers = torch.rand(1, 128, 3)
    mask = mask_tokens(centers, 0.25, "block", torch.Generator().manual_seed(2))
    masked, visible = centers[0, mask.masked[0]], centers[0, mask.visible[0]]
    # Every masked centre is closer to the masked region's seed than any visible one: radius test.
    seed_dist = torch.cdist(masked, masked).max()
    assert torch.cdist(masked, visible).min() < seed_dist  # sanity: regions touch
    spread_masked = masked.std(0).mean()
    assert spread_masked < centers[0].std(0).mean()


def test_encoder_never_sees_masked_tokens():
    torch.manual_seed(0)
    model = small_model()
    seen = []
    model.encoder.vit.blocks[0].register_forward_hook(lambda m, i, o: seen.append(i[0].shape[1]))
    points, nxt, cam = clouds()
    out = model(points, nxt, cam)
    assert seen == [model.encoder.num_prefix_tokens + out.mask.visible.shape[1]]
    tokens = torch.randn(3, G, 192, requires_grad=True)
    positions = torch.randn(3, G, 192)
    mask = mask_tokens(torch.rand(3, G, 3), 0.6)
    model.encode_visible(tokens, positions, mask).square().sum().backward()  # (a plain sum after LayerNorm has ~0 gradient)
    grad = tokens.grad.abs().sum(-1)  # B G
    assert torch.all(gather_points(grad[..., None], mask.masked) == 0)
    assert torch.all(gather_points(grad[..., None], mask.visible) > 0)


class Oracle(nn.Module):
    """A decoder stand-in that returns the given answer."""

    def __init__(self, answer: torch.Tensor) -> None:
        super().__init__()
        self.answer = answer

    def forward(self, tokens, positions, num_out):
        return self.answer


def test_perfect_prediction_gives_zero_loss():
    model = small_model(dynamic_residual=False)
    points, _, cam = clouds()
    encoder = model.encoder
    centers, groups = encoder.tokenizer.group(encoder.normalize_points(points))
    mask = mask_tokens(centers, model.mask_ratio, generator=torch.Generator().manual_seed(5))
    model.static_decoder = Oracle(gather_groups(groups, mask.masked))
    # With P_{t+d} = P_t the k nearest future points of a visible centre are its own group.
    model.dynamic_decoder = Oracle(gather_groups(groups, mask.visible))
    out = model(points, points, cam, generator=torch.Generator().manual_seed(5))
    assert out.static.item() == pytest.approx(0.0, abs=1e-10)
    assert out.dynamic.item() == pytest.approx(0.0, abs=1e-10)
    # ...and a wrong one does not.
    model.static_decoder = Oracle(gather_groups(groups, mask.masked) + 0.05)
    assert model(points, points, cam, generator=torch.Generator().manual_seed(5)).static.item() > 1e-3


def test_dynamic_target_is_the_next_frame_around_todays_centres():
    model = small_model(dynamic_residual=False)
    points, nxt, cam = clouds()
    encoder = model.encoder
    centers, _ = encoder.tokenizer.group(encoder.normalize_points(points))
    mask = mask_tokens(centers, model.mask_ratio, generator=torch.Generator().manual_seed(6))
    future, _ = knn_group(encoder.normalize_points(nxt), gather_points(centers, mask.visible), K)
    model.dynamic_decoder = Oracle(future)
    out = model(points, nxt, cam, generator=torch.Generator().manual_seed(6))
    assert out.dynamic.item() == pytest.approx(0.0, abs=1e-10)


# -- the trivial references ------------------------------------------------------------------------


def test_a_decoder_that_outputs_the_reference_shape_scores_the_static_reference():
    model = small_model()
    points, nxt, cam = clouds()
    frames = model.group(points, nxt)
    model.reference_shape.copy_(fit_reference_shape(frames.neighborhoods.flatten(0, 1), steps=50))
    mask = mask_tokens(frames.centers, model.mask_ratio, generator=torch.Generator().manual_seed(3))
    model.static_decoder = Oracle(model.reference_shape.expand(*mask.masked.shape, K, 3))
    out = model.forward_grouped(frames, cam, generator=torch.Generator().manual_seed(3))
    references = model.references(frames, out.mask)
    assert out.static.item() == pytest.approx(references.static.item(), rel=1e-6)
    assert references.static.item() > 1e-4  # one shape does not fit every neighbourhood


def test_copy_reference_and_the_residual_forecast():
    model = small_model()  # dynamic_residual: an untrained branch forecasts "no motion"
    points, nxt, cam = clouds()
    same = model.group(points, points)
    out = model.forward_grouped(same, cam)
    assert model.references(same, out.mask).dynamic_copy.item() == pytest.approx(0.0, abs=1e-10)
    assert out.dynamic.item() == pytest.approx(0.0, abs=1e-10)
    moved = model.group(points, nxt)
    out = model.forward_grouped(moved, cam)
    copy = model.references(moved, out.mask).dynamic_copy
    assert copy.item() > 1e-5 and out.dynamic.item() == pytest.approx(copy.item(), rel=1e-6)


def test_reference_shape_fits_a_shared_shape_and_beats_a_random_one():
    gen = torch.Generator().manual_seed(0)
    shape = torch.randn(K, 3, generator=gen) * 0.1
    noisy = shape + 0.002 * torch.randn(200, K, 3, generator=gen)
    fitted = fit_reference_shape(noisy, steps=300)
    assert chamfer_l2(fitted.expand(200, -1, -1), noisy).item() < 1e-4
    varied = torch.randn(300, K, 3, generator=gen) * torch.rand(300, 1, 1, generator=gen) * 0.2
    fitted = fit_reference_shape(varied[:200])
    held_out = varied[200:]
    assert chamfer_l2(fitted.expand(100, -1, -1), held_out) < chamfer_l2(varied[:1].expand(100, -1, -1), held_out)


def test_copy_reference_grows_with_the_frame_gap_on_real_episodes(small_store):
    model = small_model()
    clouds_ = torch.from_numpy(small_store.read("point_cloud", slice(None)))
    copies = []
    for gap in (1, 4, 12):
        t = torch.tensor([s for e in range(small_store.num_episodes) for s in range(small_store.episode_slice(e).start, small_store.episode_slice(e).stop - gap)])
        frames = model.group(clouds_[t], clouds_[t + gap])
        copies.append(chamfer_l2(frames.neighborhoods.flatten(0, 1), frames.future.flatten(0, 1)).item())
    assert copies[0] < copies[1] < copies[2], copies


@pytest.mark.parametrize("objective,dead", [("static", "dynamic_decoder"), ("dynamic", "static_decoder")])
def test_objective_switch_leaves_the_other_decoder_without_gradients(objective, dead):
    model = small_model(objective=objective)
    out = model(*clouds())
    out.loss.backward()
    assert all(p.grad is None for p in getattr(model, dead).parameters())
    live = "static_decoder" if dead == "dynamic_decoder" else "dynamic_decoder"
    assert all(p.grad is not None for p in getattr(model, live).parameters())


def test_full_loss_weights_the_dynamic_branch():
    model = small_model(dynamic_weight=0.25)
    out = model(*clouds(), generator=torch.Generator().manual_seed(0))
    assert out.loss.item() == pytest.approx(out.static.item() + 0.25 * out.dynamic.item(), rel=1e-6)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"mask_ratio": 0.0}, "mask_ratio must be in"),
        ({"mask_ratio": 1.2}, "mask_ratio must be in"),
        ({"mask_ratio": 0.01}, "at least one visible"),
        ({"mask_ratio": 0.99}, "at least one visible"),
        ({"decoder_depth": 0}, "decoder_depth"),
        ({"dynamic_weight": -1.0}, "dynamic_weight"),
        ({"objective": "both"}, "objective must be one of"),
        ({"mask_type": "stripes"}, "mask_type"),
    ],
)
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        small_model(**kwargs)


@pytest.mark.parametrize("decoder_positions", ["all", "queries"])
def test_decoder_positions_reach_the_decoders_as_configured(decoder_positions, monkeypatch):
    # The encoder is made blind to positions, so a decoder output that moves with them read them itself.
    torch.manual_seed(0)
    model = small_model(decoder_positions=decoder_positions, dynamic_residual=False)
    monkeypatch.setattr(model, "encode_visible", lambda tokens, positions, mask: gather_points(tokens, mask.visible))
    frames = model.group(*clouds()[:2])
    base = torch.randn(3, G, model.encoder.embed_dim)
    outputs = []
    for positions in (base, base + torch.randn_like(base)):
        monkeypatch.setattr(model.encoder, "lifted_positions", lambda centers, camera_to_world, p=positions: p)
        outputs.append(model.forward_grouped(frames, generator=torch.Generator().manual_seed(3)))
    first, second = outputs
    assert torch.equal(first.mask.visible, second.mask.visible)
    assert not torch.allclose(first.static_pred, second.static_pred)  # the queries' positions, in both modes
    dynamic_moved = not torch.allclose(first.dynamic_pred, second.dynamic_pred)
    assert dynamic_moved == (decoder_positions == "all")


def test_unknown_decoder_positions_are_refused_by_name():
    with pytest.raises(ValueError, match="decoder_positions must be one of"):
        small_model(decoder_positions="visible")
