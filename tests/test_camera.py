"""Depth to world points on a real MetaWorld scene: two cameras must see the same geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lift3dvla.envs import MujocoCamera
from lift3dvla.geometry import crop_mask
from lift3dvla.models import DEFAULT_WORKSPACE

from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE  # noqa: E402  (after lift3dvla.envs)


@pytest.fixture(scope="module")
def drawer_scene():
    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["drawer-open-v3-goal-observable"](seed=0)
    obs, _ = env.reset()
    model, data = env.unwrapped.model, env.unwrapped.data
    clouds = {}
    for name in ("corner", "corner2"):
        camera = MujocoCamera(model, name, height=160, width=160)
        frame = camera.render(data, rgb=False)
        camera.close()
        points = torch.from_numpy(frame.points)
        clouds[name] = points[crop_mask(points, *DEFAULT_WORKSPACE)]
    yield clouds, obs[:3].astype(np.float32)
    env.close()


def test_two_cameras_agree(drawer_scene):
    clouds, _ = drawer_scene
    a, b = clouds["corner"], clouds["corner2"]
    assert len(a) > 1000 and len(b) > 1000
    gen = torch.Generator().manual_seed(0)
    a = a[torch.randperm(len(a), generator=gen)[:4000]]
    b = b[torch.randperm(len(b), generator=gen)[:4000]]
    nearest = torch.cdist(a, b).min(dim=1).values
    assert nearest.median().item() < 0.02


def test_end_effector_sits_in_the_cloud(drawer_scene):
    clouds, hand = drawer_scene
    cloud = clouds["corner"].numpy()
    dist = np.linalg.norm(cloud - hand, axis=1)
    # The gripper's fingers are a few centimetres around the tool centre point.
    assert dist.min() < 0.06
    near = cloud[dist < 0.12]
    assert len(near) >= 20
    assert np.all(near.min(0) - 0.03 <= hand) and np.all(hand <= near.max(0) + 0.03)


def test_unknown_camera_lists_names(drawer_scene):
    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["reach-v3-goal-observable"](seed=0)
    with pytest.raises(ValueError, match="corner2"):
        MujocoCamera(env.unwrapped.model, "no-such-camera")
    env.close()
