"""Virtual-plane lifting and the lifted ViT encoder: geometry of the projection, trainable sets, local weights."""

from __future__ import annotations

import math

import pytest
import safetensors.torch
import timm
import torch

import torch.nn.functional as F

from lift3dvla.models import LiftedPointEncoder, VirtualPlaneEmbedding, face_coordinates
from lift3dvla.models.backbone import create_vit, oriented_sincos_grid

BOX = ((-0.5, 0.2, 0.0), (0.5, 1.0, 0.6))


def camera_pose(yaw: float, pitch: float) -> torch.Tensor:
    """A camera-to-world pose (1, 4, 4) with x right, y up, z back (MuJoCo convention)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    rx = torch.tensor([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    pose = torch.eye(4)
    pose[:3, :3] = rz @ rx
    pose[:3, 3] = torch.tensor([1.0, -1.0, 1.0])
    return pose[None]


def front_face_centre(lifting: VirtualPlaneEmbedding, pose: torch.Tensor) -> torch.Tensor:
    """The world point at the middle of the cube's front face (the face towards the camera)."""
    axes = lifting.cube_axes(1, pose)[0]
    half = (axes.abs() * lifting.half_extent[:, None]).sum(0)
    return (lifting.center + axes[:, 2] * half[2]).view(1, 1, 3)


def test_face_coordinates_put_each_face_centre_at_the_origin():
    face_centres = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    uv = face_coordinates(face_centres)  # (6 points, 6 faces, 2)
    torch.testing.assert_close(uv[range(6), range(6)], torch.zeros(6, 2))
    # Moving right moves right on the front face; seen from outside the back face mirrors it, read
    # consistently it does not.
    right = face_coordinates(torch.tensor([0.5, 0, 0]))
    assert right[0, 0] > 0 and right[1, 0] > 0
    assert face_coordinates(torch.tensor([0.5, 0, 0]), "outside")[1, 0] < 0
    with pytest.raises(ValueError, match="faces must be one of"):
        face_coordinates(torch.zeros(3), "inside")


# -- the lifted positions carry all three coordinates ---------------------------------------------


def smooth_grid(dim: int = 64, seed: int = 0) -> torch.Tensor:
    """A random smooth grid, a stand-in for a learned one: 4 x 4 noise upsampled to 14 x 14."""
    noise = torch.randn(1, dim, 4, 4, generator=torch.Generator().manual_seed(seed))
    return F.interpolate(noise, size=(14, 14), mode="bicubic", align_corners=True)[0]


def sincos_grid(dim: int = 192) -> torch.Tensor:
    return oriented_sincos_grid(14, 14, dim).reshape(14, 14, dim).permute(2, 0, 1)


def random_centres(n: int, seed: int) -> torch.Tensor:
    lo, hi = torch.tensor(BOX[0]), torch.tensor(BOX[1])
    return (lo + torch.rand(1, n, 3, generator=torch.Generator().manual_seed(seed)) * (hi - lo))


def flip_ratios(lifting: VirtualPlaneEmbedding, grid: torch.Tensor) -> list[float]:
    """Per cube axis: median |PE_3D(c) - PE_3D(c with that axis flipped)| over the median PE_3D
    distance of two random centres."""
    centres = random_centres(2000, seed=1)
    cube = lifting.cube_coordinates(centres)
    pe = lifting(centres, grid)[0]
    typical = (pe - pe.roll(1, 0)).norm(dim=-1).median()
    ratios = []
    for axis in range(3):
        flipped = cube.clone()
        flipped[..., axis] *= -1
        world = lifting.center + flipped * lifting.half_extent  # fixed view: cube axes are the world's
        ratios.append(((lifting(world, grid)[0] - pe).norm(dim=-1).median() / typical).item())
    return ratios


@pytest.mark.parametrize("grid", [sincos_grid(), smooth_grid()], ids=["sincos", "smooth"])
def test_flipping_any_cube_axis_moves_pe3d(grid):
    ratios = flip_ratios(VirtualPlaneEmbedding(*BOX, front_view="fixed"), grid)
    assert min(ratios) >= 0.25, ratios
    # The mirrored faces are blind to the depth axis: PE_3D(x, y, z) == PE_3D(x, y, -z).
    mirrored = flip_ratios(VirtualPlaneEmbedding(*BOX, front_view="fixed", faces="outside"), grid)
    assert mirrored[2] < 1e-4 and min(mirrored[:2]) >= 0.25, mirrored


def probe_r2(features: torch.Tensor, targets: torch.Tensor, hidden: int, steps: int = 1500) -> torch.Tensor:
    """R^2 per target column on the second half of the rows, of a read-out fitted on the first half:
    ridge regression (hidden 0) or a one-hidden-layer MLP."""
    torch.manual_seed(0)
    half = len(features) // 2
    x = (features - features[:half].mean(0)) / (features[:half].std(0) + 1e-6)
    if hidden == 0:
        xb = torch.cat([x, torch.ones(len(x), 1)], 1).double()
        gram = xb[:half].T @ xb[:half] + 1e-3 * half * torch.eye(xb.shape[1], dtype=torch.float64)
        pred = (xb[half:] @ torch.linalg.solve(gram, xb[:half].T @ targets[:half].double())).float()
    else:
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.GELU(), torch.nn.Linear(hidden, targets.shape[1]))
        opt = torch.optim.Adam(net.parameters(), 1e-3)
        for _ in range(steps):
            idx = torch.randint(0, half, (256,))
            loss = (net(x[idx]) - targets[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = net(x[half:])
    truth = targets[half:]
    return 1 - (pred - truth).square().sum(0) / (truth - truth.mean(0)).square().sum(0)


@pytest.mark.parametrize("grid", [sincos_grid(), smooth_grid()], ids=["sincos", "smooth"])
def test_cube_coordinates_can_be_read_back_from_pe3d(grid):
    """PE_3D is injective and smooth enough that a small MLP reads every axis back on held-out
    centres; a linear read-out gets at most two axes' worth in all (lifting.py's module docstring),
    and mirrored faces lose the depth axis whatever the read-out."""
    centres = random_centres(6000, seed=2)
    for faces, nonlinear_floor in (("consistent", 0.98), ("outside", None)):
        lifting = VirtualPlaneEmbedding(*BOX, front_view="fixed", faces=faces)
        pe, cube = lifting(centres, grid)[0], lifting.cube_coordinates(centres)[0]
        mlp = probe_r2(pe, cube, hidden=256)
        if nonlinear_floor is None:
            assert mlp[2] < 0.1, mlp
        else:
            assert mlp.min() >= nonlinear_floor, mlp
    linear = probe_r2(pe, cube, hidden=0)
    assert linear.sum() <= 2.05, linear


def test_oriented_grid_varies_over_its_cells_and_mixes_the_axes():
    grid = sincos_grid()  # (D, 14, 14)
    spread = grid.flatten(1).amax(1) - grid.flatten(1).amin(1)
    assert spread.min() >= 0.05, spread.min()
    # Not a sum f(u) + g(v), as MAE's grid is: the interaction left after removing row and column
    # means is a large part of the variance.
    centred = grid - grid.mean((1, 2), keepdim=True)
    interaction = centred - centred.mean(1, keepdim=True) - centred.mean(2, keepdim=True)
    assert interaction.square().sum() > 0.3 * centred.square().sum()
    mae = create_vit("vit_tiny_patch16_224", depth=1, scratch_grid="axis")
    mae_grid = mae.pos_embed[0, 1:].reshape(14, 14, -1).permute(2, 0, 1)
    mae_spread = mae_grid.flatten(1).amax(1) - mae_grid.flatten(1).amin(1)
    assert (mae_spread < 0.05).sum() > 50  # what the oriented grid replaces
    with pytest.raises(ValueError, match="scratch_grid must be one of"):
        create_vit("vit_tiny_patch16_224", depth=1, scratch_grid="learned")


@pytest.mark.parametrize("front_view,pose", [("fixed", None), ("camera", camera_pose(0.7, -0.9))])
def test_front_face_middle_reads_the_grid_centre(front_view, pose):
    lifting = VirtualPlaneEmbedding(*BOX, front_view=front_view)
    grid = torch.randn(16, 7, 7)
    point = front_face_centre(lifting, pose if pose is not None else torch.eye(4)[None])
    faces = lifting.face_embeddings(point, grid, pose)  # (1, 1, 6, D)
    torch.testing.assert_close(faces[0, 0, 0], grid[:, 3, 3])
    pe = lifting(point, grid, pose)
    torch.testing.assert_close(pe[0, 0], faces[0, 0].mean(0))


def test_bilinear_sampling_and_clamping():
    lifting = VirtualPlaneEmbedding(*BOX, front_view="fixed")
    grid = torch.arange(9.0).reshape(1, 3, 3)
    lo, hi = torch.tensor(BOX[0]), torch.tensor(BOX[1])
    # Top-left corner of the front face (x = -1, y = +1, z = +1) reads grid[0, 0]; beyond the box clamps.
    corner = torch.stack([lo[0], hi[1], hi[2]]).view(1, 1, 3)
    outside = (corner + torch.tensor([-5.0, 5.0, 5.0])).view(1, 1, 3)
    for p in (corner, outside):
        assert lifting.face_embeddings(p, grid)[0, 0, 0, 0].item() == pytest.approx(0.0, abs=1e-5)
    # A quarter of the way across the top row lies half-way between cells 0 and 1.
    quarter = torch.stack([lo[0] + (hi[0] - lo[0]) / 4, hi[1], hi[2]]).view(1, 1, 3)
    assert lifting.face_embeddings(quarter, grid)[0, 0, 0, 0].item() == pytest.approx(0.5, abs=1e-5)


def test_rotating_the_camera_changes_which_cells_are_read():
    centers = torch.tensor(BOX[0]) + torch.rand(1, 20, 3) * (torch.tensor(BOX[1]) - torch.tensor(BOX[0]))
    grid = torch.randn(8, 14, 14)
    camera = VirtualPlaneEmbedding(*BOX, front_view="camera")
    fixed = VirtualPlaneEmbedding(*BOX, front_view="fixed")
    a, b = camera_pose(0.2, -0.8), camera_pose(1.4, -0.5)
    uv_a = face_coordinates(camera.cube_coordinates(centers, a))
    uv_b = face_coordinates(camera.cube_coordinates(centers, b))
    assert (uv_a - uv_b).abs().max() > 0.1
    assert not torch.allclose(camera(centers, grid, a), camera(centers, grid, b))
    torch.testing.assert_close(fixed(centers, grid, a), fixed(centers, grid, b))
    with pytest.raises(ValueError, match="camera_to_world"):
        camera(centers, grid, None)


def small_encoder(**kwargs) -> LiftedPointEncoder:
    return LiftedPointEncoder(depth=2, num_groups=16, group_size=8, workspace_min=BOX[0], workspace_max=BOX[1], **kwargs)


def cloud(batch: int = 2, n: int = 128) -> torch.Tensor:
    lo, hi = torch.tensor(BOX[0]), torch.tensor(BOX[1])
    return lo + torch.rand(batch, n, 3) * (hi - lo)


def test_encoder_shapes_and_image_path():
    encoder = small_encoder()
    out = encoder(cloud(), camera_pose(0.3, -0.7).expand(2, 4, 4))
    assert out.tokens.shape == (2, 16, 192) and out.pooled.shape == (2, 192)
    image = encoder.forward_image(torch.randn(2, 3, 224, 224))
    assert image.tokens.shape == (2, 196, 192) and image.pooled.shape == (2, 192)
    # From scratch, the grid is a fixed sine-cosine embedding.
    assert not encoder.vit.pos_embed.requires_grad
    assert encoder.positional_grid().shape == (192, 14, 14)


@pytest.mark.parametrize(
    "trainable,expect",
    [
        ("lift3d", lambda n: "lora_" in n or n.startswith("tokenizer.") or n == "vit.cls_token" or ".norm" in n or n.startswith("vit.norm")),
        ("lora+tokenizer", lambda n: "lora_" in n or n.startswith("tokenizer.")),
        ("lora", lambda n: "lora_" in n),
        ("all", lambda n: n != "vit.pos_embed" and not n.startswith("vit.patch_embed.")),  # points bypass patches
    ],
)
def test_gradients_reach_exactly_the_declared_set(trainable, expect):
    encoder = small_encoder(lora_rank=2, trainable=trainable)
    out = encoder(cloud(), camera_pose(0.3, -0.7).expand(2, 4, 4))
    (out.pooled.square().sum() + out.tokens.square().mean()).backward()
    names = dict(encoder.named_parameters())
    got = {n for n, p in names.items() if p.grad is not None and p.grad.abs().sum() > 0}
    # lora_B starts at zero, so lora_A gets no gradient on the first step; lora_B always does.
    wanted = {n for n in names if expect(n) and not n.endswith("lora_A.default.weight")}
    assert wanted <= got
    assert got <= {n for n in names if expect(n)}


def test_trainable_none_and_bad_declarations():
    encoder = small_encoder(lora_rank=2, trainable="none")
    assert not any(p.requires_grad for p in encoder.parameters())
    with pytest.raises(ValueError, match="lora_rank"):
        small_encoder(trainable="lora")
    with pytest.raises(ValueError, match="trainable must be one of"):
        small_encoder(trainable="some")


def test_bad_backbones_are_named():
    with pytest.raises(ValueError, match="positional-embedding grid"):
        create_vit("vit_tiny_patch16_224", depth=1, pos_embed="none")
    with pytest.raises(ValueError, match="positional-embedding grid"):
        create_vit("resnet18")
    with pytest.raises(ValueError, match="not a timm model"):
        create_vit("no_such_vit")


@pytest.fixture(scope="module")
def saved_vit(tmp_path_factory):
    """A small timm ViT built here, saved as the paper backbones' weights would be, and its state."""
    folder = tmp_path_factory.mktemp("weights")
    model = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, depth=3)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    safetensors.torch.save_file(state, folder / "model.safetensors")
    torch.save(state, folder / "weights.pth")
    return folder, state


@pytest.mark.parametrize("filename", ["model.safetensors", "weights.pth", None])
def test_local_weights_load_through_the_backbone_path(saved_vit, filename):
    folder, state = saved_vit
    if filename is None:  # a directory holding the weights
        (folder / "dir").mkdir(exist_ok=True)
        (folder / "dir" / "model.safetensors").write_bytes((folder / "model.safetensors").read_bytes())
        path = folder / "dir"
    else:
        path = folder / filename
    encoder = LiftedPointEncoder(pretrained_path=str(path), depth=None, num_groups=16, group_size=8)
    loaded = encoder.vit.state_dict()
    for key, value in state.items():
        torch.testing.assert_close(loaded[key], value)
    assert encoder.vit.pos_embed.requires_grad  # a pretrained grid is a parameter, not the sine-cosine one


def test_mismatched_or_missing_weights_are_reported(saved_vit, tmp_path):
    folder, _ = saved_vit
    with pytest.raises(ValueError, match="does not match backbone"):
        LiftedPointEncoder(backbone="vit_small_patch16_224", pretrained_path=str(folder / "model.safetensors"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LiftedPointEncoder(pretrained_path=str(tmp_path / "missing.pth"))
    with pytest.raises(FileNotFoundError, match="holds no weights"):
        LiftedPointEncoder(pretrained_path=str(tmp_path))


def test_stage_two_lora_on_an_encoder_with_stage_one_lora_merges_it_first(tmp_path):
    from lift3dvla.models import load_lifted_encoder

    torch.manual_seed(0)
    encoder = LiftedPointEncoder(depth=2, num_groups=8, group_size=8, lora_rank=8, trainable="lora")
    for name, param in encoder.named_parameters():
        if "lora_B" in name:  # peft starts B at zero: give the stage-1 adapters an effect to keep
            param.data.normal_(0, 0.5)
    encoder.eval()
    points, camera = torch.rand(2, 64, 3) - 0.5, torch.eye(4).expand(2, 4, 4)
    reference = encoder(points, camera).tokens
    encoder.save_export(tmp_path / "encoder.pt")
    stage2 = load_lifted_encoder(tmp_path / "encoder.pt", lora_rank=2, trainable="lora").eval()
    torch.testing.assert_close(stage2(points, camera).tokens, reference, atol=1e-4, rtol=1e-4)
    ranks = {p.shape[0] for n, p in stage2.named_parameters() if "lora_A" in n}
    assert ranks == {2} and stage2.config["lora_rank"] == 2
    assert {n for n, p in stage2.named_parameters() if p.requires_grad} == {n for n, _ in stage2.named_parameters() if "lora_" in n}
    kept = load_lifted_encoder(tmp_path / "encoder.pt").eval()  # no lora_rank: stage 1's adapters stay
    assert {p.shape[0] for n, p in kept.named_parameters() if "lora_A" in n} == {8}
    torch.testing.assert_close(kept(points, camera).tokens, reference)


def small_stage1_export(path):
    """A small fresh lifted encoder exported to ``path`` (a stand-in stage-1 file): a batch of points,
    their camera poses and the tokens it gives them."""
    torch.manual_seed(0)
    encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8).eval()
    points, camera = torch.rand(2, 64, 3) * 0.4 - 0.2, torch.eye(4).expand(2, 4, 4)
    encoder.save_export(path)
    return points, camera, encoder(points, camera).tokens


def test_centre_embedding_starts_at_zero_learns_with_the_tokenizer_and_survives_export(tmp_path):
    """A stage-1 encoder given the centre embedding computes what it did; once its weights move, tokens
    change linearly with their centres; the export rebuilds it."""
    from lift3dvla.models import load_encoder, load_lifted_encoder

    points, camera, reference = small_stage1_export(tmp_path / "encoder.pt")
    stage2 = load_lifted_encoder(tmp_path / "encoder.pt", trainable="lift3d", lora_rank=2, centre_embedding=True).eval()
    torch.testing.assert_close(stage2(points, camera).tokens, reference, atol=1e-5, rtol=1e-5)
    assert stage2.centre_embed.weight.requires_grad and stage2.config["centre_embedding"]
    assert not load_lifted_encoder(tmp_path / "encoder.pt", trainable="lora", lora_rank=2, centre_embedding=True).centre_embed.weight.requires_grad
    with torch.no_grad():
        stage2.centre_embed.weight.normal_()
        centers = torch.rand(2, 8, 3) - 0.5
        moved = stage2.lifted_positions(centers + 0.1, camera) - stage2.lifted_positions(centers, camera)
        lifted_only = stage2.lifting(centers + 0.1, stage2.positional_grid(), camera) - stage2.lifting(centers, stage2.positional_grid(), camera)
        torch.testing.assert_close(moved - lifted_only, (0.1 * stage2.centre_embed.weight.sum(1)).expand_as(moved), atol=1e-5, rtol=1e-5)
    stage2.save_export(tmp_path / "stage2.pt")
    rebuilt = load_encoder(tmp_path / "stage2.pt").eval()
    torch.testing.assert_close(rebuilt(points, camera).tokens, stage2(points, camera).tokens)


def test_absolute_points_start_at_zero_then_read_where_the_points_are(tmp_path):
    """A loaded encoder given the tokenizer's absolute inputs computes what it did; once they have
    weights, moving every point of a group by the same amount (its offsets unchanged) changes its token."""
    from lift3dvla.models import load_encoder, load_lifted_encoder

    points, camera, reference = small_stage1_export(tmp_path / "encoder.pt")
    stage2 = load_lifted_encoder(tmp_path / "encoder.pt", trainable="lift3d", lora_rank=2, absolute_points=True).eval()
    torch.testing.assert_close(stage2(points, camera).tokens, reference, atol=1e-5, rtol=1e-5)
    assert stage2.tokenizer.embed.absolute.weight.requires_grad and stage2.config["absolute_points"]
    embed = stage2.tokenizer.embed
    offsets, centers = torch.rand(1, 4, 8, 3) - 0.5, torch.rand(1, 4, 3) - 0.5
    torch.testing.assert_close(embed(offsets, centers), embed(offsets, centers + 0.3))  # zero weights: blind to where
    with torch.no_grad():
        embed.absolute.weight.normal_()
    assert not torch.allclose(embed(offsets, centers), embed(offsets, centers + 0.3), atol=1e-3)
    stage2.save_export(tmp_path / "stage2.pt")
    torch.testing.assert_close(load_encoder(tmp_path / "stage2.pt").eval()(points, camera).tokens, stage2(points, camera).tokens)
