"""Virtual-plane lifting and the lifted ViT encoder: geometry of the projection, trainable sets, local weights."""

from __future__ import annotations

import math

import pytest
import safetensors.torch
import timm
import torch

from lift3dvla.models import LiftedPointEncoder, VirtualPlaneEmbedding, face_coordinates
from lift3dvla.models.backbone import create_vit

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
    # Moving right in the world moves right on the front face and left on the back face.
    right = face_coordinates(torch.tensor([0.5, 0, 0]))
    assert right[0, 0] > 0 and right[1, 0] < 0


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
