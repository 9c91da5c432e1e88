"""The MetaWorld point-cloud environment on the real simulator: tasks, observations, seeding, clouds."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import metaworld
import mujoco
import numpy as np
import pytest
import torch
from metaworld.evaluation import evaluation
from metaworld.policies import ENV_POLICY_MAP

from lift3dvla.envs import (
    ALL_TASKS,
    DEFAULT_CROP_BOX,
    EVAL_SEED_OFFSET,
    INSTRUCTIONS,
    PAPER13,
    EmptyCropError,
    MetaWorldPointCloudEnv,
    MujocoCamera,
    instruction,
    make_vector_env,
    resolve_tasks,
    sample_cloud,
)
from lift3dvla.envs.pointcloud import DepthCrop, farthest_point_indices
from lift3dvla.envs.scripted import record_demonstration, scripted_policy
from lift3dvla.geometry import crop_mask, depth_to_world_points
from lift3dvla.geometry.sampling import farthest_point_sample_loop


def rollout(env: MetaWorldPointCloudEnv, seed: int, steps: int) -> list[dict]:
    """Observations of a scripted rollout, copied."""
    policy = scripted_policy(env.task)
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    for _ in range(steps):
        obs, *_ = env.step(np.clip(policy.get_action(env.last_raw_obs), -1, 1))
        observations.append(obs)
    return observations


@pytest.fixture(scope="module")
def reach_env():
    env = MetaWorldPointCloudEnv("reach", rgb=True, point_colors=True)
    yield env
    env.close()


# -- task names ------------------------------------------------------------------------------


def test_task_lists_match_metaworld():
    v3 = {name.removesuffix("-v3") for name in metaworld.env_dict.ALL_V3_ENVIRONMENTS}
    assert set(ALL_TASKS) == v3 and len(ALL_TASKS) == 50
    assert set(PAPER13) <= v3 and len(set(PAPER13)) == 13
    assert {f"{t}-v3" for t in ALL_TASKS} == set(ENV_POLICY_MAP)
    assert len(set(INSTRUCTIONS.values())) == 50 and all(len(text.split()) >= 3 for text in INSTRUCTIONS.values())
    assert EVAL_SEED_OFFSET >= 100_000


def test_resolve_tasks():
    assert resolve_tasks("paper13") == list(PAPER13)
    assert resolve_tasks("reach-v3, drawer-open,reach") == ["reach", "drawer-open"]
    assert resolve_tasks(["button-press"]) == ["button-press"]
    assert len(resolve_tasks("all")) == 50
    assert instruction("drawer-open-v3") == INSTRUCTIONS["drawer-open"]
    with pytest.raises(ValueError, match="unknown MetaWorld task 'reech'.*drawer-open"):
        resolve_tasks("reach,reech")
    with pytest.raises(ValueError, match="no task"):
        resolve_tasks(" , ")


# -- observations ----------------------------------------------------------------------------


def test_observation_shapes_and_space(reach_env):
    obs, info = reach_env.reset(seed=3)
    assert obs["point_cloud"].shape == (1024, 3) and obs["point_cloud"].dtype == np.float32
    assert obs["point_rgb"].shape == (1024, 3) and obs["point_rgb"].dtype == np.uint8
    assert obs["rgb"].shape == (224, 224, 3) and obs["rgb"].dtype == np.uint8
    assert obs["state"].shape == (4,) and obs["intrinsics"].shape == (3, 3) and obs["camera_to_world"].shape == (4, 4)
    assert reach_env.observation_space.contains(obs)
    np.testing.assert_allclose(obs["state"][:3], reach_env.metaworld_env.get_endeff_pos(), atol=1e-6)
    assert info["success"] is False and info["crop_count"] > 1024
    obs, reward, terminated, truncated, info = reach_env.step(np.zeros(4, dtype=np.float32))
    assert isinstance(info["success"], bool) and not terminated and not truncated


def test_cloud_in_crop_box_and_end_effector_in_cloud(reach_env):
    lo, hi = (np.array(v, dtype=np.float32) for v in DEFAULT_CROP_BOX)
    for obs in rollout(reach_env, seed=5, steps=30)[::10]:
        cloud, hand = obs["point_cloud"], obs["state"][:3]
        assert np.all(cloud >= lo) and np.all(cloud <= hi)
        dist = np.linalg.norm(cloud - hand, axis=1)
        # FPS keeps roughly one point per 2-3 cm; the gripper's fingers are a few cm around the TCP.
        assert dist.min() < 0.05
        assert (dist < 0.1).sum() >= 5


def test_first_frame_shows_this_episodes_goal():
    """MetaWorld places reach's goal sphere (a site) after its last forward pass at reset."""
    env = MetaWorldPointCloudEnv("reach")
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        goal = env.metaworld_env._target_pos
        # the sphere's radius is 2 cm; FPS keeps several of its points
        assert (np.linalg.norm(obs["point_cloud"] - goal, axis=1) < 0.03).sum() >= 3
    env.close()


def test_same_seed_identical_arrays():
    a, b = (MetaWorldPointCloudEnv("drawer-open", rgb=True) for _ in range(2))
    rollout(b, seed=99, steps=5)  # b's history differs before the seeded reset
    first, second = rollout(a, seed=7, steps=12), rollout(b, seed=7, steps=12)
    for x, y in zip(first, second):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)
    other = rollout(a, seed=8, steps=0)[0]
    assert not np.array_equal(other["point_cloud"], first[0]["point_cloud"])  # seeds move the objects
    a.close()
    b.close()


def test_truncation_and_success_info():
    env = MetaWorldPointCloudEnv("reach", num_points=64, max_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4))[3] for _ in range(3)]
    assert flags == [False, False, True]
    demo_env = MetaWorldPointCloudEnv("reach", num_points=64)
    demo = record_demonstration(demo_env, scripted_policy("reach"), seed=0)
    assert demo.success and demo.length == demo.success_step + 5
    env.close()
    demo_env.close()


def test_bad_settings():
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        MetaWorldPointCloudEnv("no-such-task")
    with pytest.raises(ValueError, match="crop box"):
        MetaWorldPointCloudEnv("reach", crop_min=(0, 0, 1), crop_max=(1, 1, 0))
    env = MetaWorldPointCloudEnv("reach", num_points=64, crop_min=(5, 5, 5), crop_max=(6, 6, 6))
    with pytest.raises(EmptyCropError, match=r"crop box min=\(5.0, 5.0, 5.0\)"):
        env.reset(seed=0)
    env.close()


# -- camera and cloud processing ---------------------------------------------------------------


def test_camera_depth_matches_mujoco_renderer_and_geometry(reach_env):
    reach_env.reset(seed=1)
    model, data = reach_env.metaworld_env.model, reach_env.metaworld_env.data
    camera = MujocoCamera(model, "corner", 96, 128)
    frame = camera.render(data)
    renderer = mujoco.Renderer(model, 96, 128)
    renderer.enable_depth_rendering()
    renderer.update_scene(data, camera="corner")
    np.testing.assert_allclose(frame.depth, renderer.render(), rtol=1e-6)
    reference = depth_to_world_points(
        torch.from_numpy(frame.depth)[None].double(), torch.from_numpy(camera.intrinsics), torch.from_numpy(frame.camera_to_world).double()
    )[0]
    near = frame.depth.reshape(-1) < 5.0  # background pixels sit at the far plane, ~100 m away
    np.testing.assert_allclose(frame.points[near], reference[near].numpy(), atol=1e-5)
    assert frame.rgb.shape == (96, 128, 3) and frame.rgb.std() > 10
    renderer.close()
    camera.close()


def test_depth_crop_equals_cropping_every_lifted_pixel(reach_env):
    for seed, box in ((4, DEFAULT_CROP_BOX), (5, ((-0.2, 0.5, 0.0), (0.3, 0.9, 0.3)))):
        reach_env.reset(seed=seed)
        data = reach_env.metaworld_env.data
        frame = reach_env.camera.render(data, rgb=False)
        everything = torch.from_numpy(frame.points)
        inside = crop_mask(everything, *box)
        rays, origin = reach_env.camera.world_rays(frame.camera_to_world)
        crop = DepthCrop(*box)
        points, pixels = crop(frame.depth, rays, origin)
        np.testing.assert_array_equal(pixels, np.flatnonzero(inside.numpy()))
        np.testing.assert_allclose(points, everything[inside].numpy(), atol=1e-6)
        # The same float32 arithmetic as lifting with numpy, so stores stay bit-identical.
        np.testing.assert_array_equal(points, frame.depth.reshape(-1)[pixels, None] * rays[pixels] + origin)
        # No reading (0 or NaN) is never lifted, even where it would fall in the box.
        holes = frame.depth.copy().reshape(-1)
        holes[pixels[::2]] = 0.0
        holes[pixels[1::4]] = np.nan
        _, kept = crop(holes.reshape(frame.depth.shape), rays, origin)
        np.testing.assert_array_equal(kept, pixels[3::4])
    with pytest.raises(ValueError, match="pixels"):
        crop(frame.depth[:-1], rays, origin)


def test_fast_fps_picks_the_same_sequence_as_geometry_fps(reach_env):
    # A rendered frame's cloud is a depth grid: many exactly equal distances, so this checks the tie order.
    obs, _ = reach_env.reset(seed=2)
    frame = reach_env.camera.render(reach_env.metaworld_env.data, rgb=False)
    points = torch.from_numpy(frame.points)
    inside = points[crop_mask(points, *DEFAULT_CROP_BOX)]
    reference = farthest_point_sample_loop(inside[None], 1024, torch.zeros(1, dtype=torch.long))[0].numpy()
    np.testing.assert_array_equal(farthest_point_indices(inside.numpy(), 1024), reference)


def test_sample_cloud_repeats_and_errors():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    colors = rng.integers(0, 255, (500, 3), dtype=np.uint8)
    few = sample_cloud(points, (0, 0, 0), (1, 1, 1), num_points=100, colors=colors)
    inside = ((points >= 0) & (points <= 1)).all(1)
    assert few.source_count == inside.sum() < 100
    assert few.points.shape == (100, 3) and len(np.unique(few.points, axis=0)) == inside.sum()
    lookup = {tuple(p): tuple(c) for p, c in zip(points[inside], colors[inside])}
    assert all(lookup[tuple(p)] == tuple(c) for p, c in zip(few.points, few.colors))
    with pytest.raises(EmptyCropError, match="keeps none"):
        sample_cloud(points, (2, 2, 2), (3, 3, 3), num_points=10)


# -- gymnasium and MetaWorld's evaluation harness ------------------------------------------------


class ScriptedAgent:
    """MetaWorld's Agent protocol, acting with the scripted policy on each sub-env's raw state."""

    def __init__(self, envs: gym.vector.SyncVectorEnv) -> None:
        self.envs = envs

    def reset(self, env_mask) -> None:
        pass

    def eval_action(self, observations) -> np.ndarray:
        actions = [scripted_policy(env.unwrapped.task).get_action(env.unwrapped.last_raw_obs) for env in self.envs.envs]
        return np.clip(np.stack(actions), -1, 1)


def test_metaworld_evaluation_harness_drives_the_vector_env():
    envs = make_vector_env(["reach", "button-press"], num_points=64)
    assert envs.observation_space["point_cloud"].shape == (2, 64, 3)
    mean_success, _, per_task, returns = evaluation(ScriptedAgent(envs), envs, num_episodes=1)
    assert set(per_task) == {"reach-v3", "button-press-v3"}
    assert mean_success == 1.0 and all(len(r) == 1 for r in returns.values())
    envs.close()


@pytest.mark.slow
def test_async_vector_env_in_spawned_processes():
    envs = make_vector_env(["reach"], envs_per_task=2, vectorization="async", num_points=64)
    obs, _ = envs.reset(seed=EVAL_SEED_OFFSET)
    assert obs["point_cloud"].shape == (2, 64, 3)
    assert not np.array_equal(obs["point_cloud"][0], obs["point_cloud"][1])  # seeds S and S + 1
    obs, *_ = envs.step(np.zeros((2, 4), dtype=np.float32))
    envs.close()


def test_render_then_train_in_one_process():
    """METHOD.md's known crash: OSMesa set up, then a first torch._dynamo import (Adam) -> segfault."""
    script = (
        "import lift3dvla.envs, torch\n"
        "from lift3dvla.envs import MetaWorldPointCloudEnv\n"
        "env = MetaWorldPointCloudEnv('reach', num_points=64); env.reset(seed=0)\n"
        "p = torch.nn.Parameter(torch.ones(3)); opt = torch.optim.Adam([p]); p.sum().backward(); opt.step()\n"
        "env.close(); print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-2000:]
