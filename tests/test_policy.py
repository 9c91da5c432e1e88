"""Single-task policy, rollouts in real MetaWorld, the eval CLI and MetaWorld's own harness."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch import Callback, Trainer
from lightning.pytorch.loggers import TensorBoardLogger
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from lift3dvla.callbacks import PreciseBatchNorm, RolloutEvaluation
from lift3dvla.data import ActionChunkDataModule, DemoStore
from lift3dvla.data.collect import CollectConfig, collect
from lift3dvla.data.store import store_path
from lift3dvla.envs import MetaWorldPointCloudEnv, make_vector_env
from lift3dvla.envs.scripted import scripted_policy
from lift3dvla.evaluation import evaluate, load_policy, run_episode, summarize
from lift3dvla.evaluation.intervals import wilson_interval
from lift3dvla.evaluation.metaworld_agent import MetaWorldAgent
from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
from lift3dvla.models.heads import TokenKeypoints, TokenPointNet
from lift3dvla.policies import MLPPolicy
from lift3dvla.training import SingleTaskPolicy

ROOT = Path(__file__).resolve().parents[1]


TASK = "button-press"  # its target is visible in the cloud (reach's goal is not)
DIMS = {"state_dim": 4, "action_dim": 4}  # MetaWorld's (``lift3dvla fit`` takes them from the data)


def datamodule(store_dir, task: str = "reach", **kwargs) -> ActionChunkDataModule:
    defaults = {"batch_size": 32, "num_points": 64, "horizon": 2, "val_episodes": 0.0}
    return ActionChunkDataModule(str(store_dir), task, **{**defaults, **kwargs})


@pytest.fixture(scope="module")
def button_store_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("button")
    collect(CollectConfig(tasks=(TASK,), episodes=3, out=str(out), num_points=128, rgb=False))
    return out


@pytest.fixture(scope="module")
def trained(button_store_dir, tmp_path_factory):
    """A PointNet + state policy overfit on three button-press demonstrations. 400 steps: at 250 the
    rollouts passed or failed with torch's thread count (a CLI test earlier in the suite sets one thread)."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("policy")
    module = SingleTaskPolicy(horizon=2, execute_steps=1, lr=3e-3, **DIMS)
    trainer = Trainer(accelerator="cpu", max_steps=400, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, default_root_dir=out)
    trainer.fit(module, datamodule=datamodule(button_store_dir, TASK, num_points=128))
    path = out / "policy.ckpt"
    trainer.save_checkpoint(path)
    return module.policy.eval(), path


def test_overfit_policy_solves_its_demonstrations(trained, button_store_dir):
    policy, _ = trained
    seeds = DemoStore.open(store_path(button_store_dir, TASK)).episode_seeds
    env = MetaWorldPointCloudEnv(TASK, **policy.env_kwargs())
    results = [run_episode(policy, env, TASK, int(seed), max_steps=200) for seed in seeds]
    env.close()
    assert sum(r.success for r in results) >= 2, [(r.success, r.steps) for r in results]


def test_rollouts_record_how_far_each_got(tmp_path):
    """shelf-place reports its stages: MetaWorld's scripted policy reaches the block, then grasps it,
    then succeeds, in that order, and ends near the goal; a policy that never moves reaches none of
    them. summarize gives the share of rollouts that reached each stage."""

    class Scripted:
        def __init__(self, env):
            self.env, self.expert = env, scripted_policy("shelf-place")

        def reset(self):
            pass

        def act(self, observation):
            return self.expert.get_action(self.env.last_raw_obs)

    class Still:
        def reset(self):
            pass

        def act(self, observation):
            return np.zeros(4, dtype=np.float32)

    env = MetaWorldPointCloudEnv("shelf-place", num_points=64)
    expert = run_episode(Scripted(env), env, "shelf-place", seed=7, max_steps=300)
    still = run_episode(Still(), env, "shelf-place", seed=7, max_steps=20)
    env.close()
    assert expert.success, expert
    assert expert.phases["near_object"] <= expert.phases["grasp_success"] <= expert.first_success_step
    assert expert.closest_obj_to_target <= 0.07 < still.closest_obj_to_target
    assert still.phases == {"near_object": None, "grasp_success": None}
    rates = summarize([expert, still], [0], 2)["per_task"]["shelf-place"]["phase_rates"]
    assert rates == {"near_object": 0.5, "grasp_success": 0.5}


def test_checkpoint_reloads_and_acts_identically(trained):
    policy, path = trained
    reloaded = load_policy(path)
    env = MetaWorldPointCloudEnv(TASK, **policy.env_kwargs())
    obs, _ = env.reset(seed=123)
    policy.reset(), reloaded.reset()
    for _ in range(3):
        a, b = policy.act(obs), reloaded.act(obs)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(a)
    env.close()
    torch.testing.assert_close(reloaded.action_normalizer.low, policy.action_normalizer.low)


def test_rollouts_are_deterministic_and_summaries_match_episodes(trained):
    _, path = trained
    first = evaluate(str(path), [TASK], [0, 1], 2, workers=0, max_steps=30, progress=False)
    second = evaluate(str(path), [TASK], [0, 1], 2, workers=0, max_steps=30, progress=False)
    assert not any(r.error for r in first)
    assert [r.to_json() for r in first] == [r.to_json() for r in second]
    summary = summarize(first, [0, 1], 2)
    rates = summary["per_task"][TASK]["success_rate_per_seed"]
    assert rates["0"] == np.mean([r.success for r in first[:2]]) and rates["1"] == np.mean([r.success for r in first[2:]])


def test_a_failing_rollout_is_reported_and_the_rest_go_on(trained):
    _, path = trained
    results = evaluate(str(path), ["no-such-task", TASK], [0], 1, workers=0, max_steps=5, progress=False)
    bad, good = results
    assert (bad.task, bad.success) == ("no-such-task", False) and "no-such-task" in bad.error
    assert good.task == TASK and good.error is None and good.steps > 0


@pytest.mark.slow  # a spawned pool whose worker dies
def test_a_dead_rollout_worker_is_reported_and_the_rest_go_on(trained, tmp_path, monkeypatch):
    from lift3dvla.envs import instruction

    _, path = trained
    # Spawned workers start with this PYTHONPATH, whose sitecustomize makes the policy die on reach.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT / "tests/helpers/crash_on_instruction"), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("LIFT3DVLA_CRASH_INSTRUCTION", instruction("reach"))
    results = evaluate(str(path), ["reach", TASK], [0], 1, workers=1, max_steps=5, progress=False)
    dead, alive = results
    assert (dead.task, dead.seed, dead.success) == ("reach", 100_000, False) and "worker process died" in dead.error
    assert alive.task == TASK and alive.error is None and alive.steps == 5


def eval_cli(*args: str) -> int:
    """``lift3dvla eval ...`` in this process: its exit code."""
    from lift3dvla.cli import main

    return main(["eval", *args])


def test_eval_cli_writes_the_documented_json(trained, tmp_path, capsys):
    _, path = trained
    out = tmp_path / "eval.json"
    assert eval_cli("--ckpt", str(path), "--tasks", TASK, "--episodes", "2", "--seeds", "0,1", "--workers", "0", "--max-steps", "20",
                    "--out", str(out), "--video-dir", str(tmp_path / "videos"), "--no-progress") == 0, capsys.readouterr().err[-3000:]
    report = json.loads(out.read_text())
    assert {"per_episode", "per_task", "overall", "checkpoint", "config", "versions"} <= set(report)
    episodes = report["per_episode"]
    assert len(episodes) == 4
    assert {"task", "seed", "success", "first_success_step", "episode_return"} <= set(episodes[0])
    row = report["per_task"][TASK]
    by_seed = [np.mean([e["success"] for e in episodes[:2]]), np.mean([e["success"] for e in episodes[2:]])]
    assert list(row["success_rate_per_seed"].values()) == by_seed
    assert row["success_rate"] == pytest.approx(np.mean(by_seed)) and row["std"] == pytest.approx(np.std(by_seed))
    assert report["overall"]["success_rate"] == pytest.approx(row["success_rate"])
    assert list((tmp_path / "videos").glob(f"{TASK}-*.gif"))
    successes = sum(e["success"] for e in episodes)  # the printed line counts the rollouts, with their interval
    low, high = wilson_interval(successes, 4)
    assert f"{successes}/4 rollouts succeeded: {successes / 4:.0%} [{low:.0%}, {high:.0%}] (Wilson 95%)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args,message",
    [
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--tasks", "no-such-task"], "valid"),
        (["--seeds", "a,b"], "--seeds"),
    ],
)
def test_eval_cli_rejects_bad_input_before_rollouts(trained, tmp_path, capsys, args, message):
    _, path = trained
    code = eval_cli("--ckpt", str(path), "--out", str(tmp_path / "e.json"), *args)
    err = capsys.readouterr().err
    assert code == 2 and message in err, err[-2000:]
    assert not (tmp_path / "e.json").exists()


def test_eval_cli_refuses_a_checkpoint_that_is_not_a_policy(tmp_path, capsys):
    fake = tmp_path / "gcmae.ckpt"
    torch.save({"state_dict": {}, "encoder_export": {}}, fake)
    assert eval_cli("--ckpt", str(fake), "--tasks", "reach", "--out", str(tmp_path / "e.json")) == 2
    assert "not a lift3dvla policy checkpoint" in capsys.readouterr().err


def test_policy_rejects_bad_settings(small_store_dir, tmp_path):
    with pytest.raises(ValueError, match="execute_steps"):
        SingleTaskPolicy(horizon=2, execute_steps=3, **DIMS)
    policy = SingleTaskPolicy(state_dim=7, action_dim=7)
    trainer = Trainer(accelerator="cpu", max_steps=1, logger=False, default_root_dir=tmp_path, enable_progress_bar=False)
    with pytest.raises(ValueError, match="action_dim=4"):
        trainer.fit(policy, datamodule=datamodule(small_store_dir))


def test_seven_dof_actions_work_by_configuration():
    policy = MLPPolicy(PointNetEncoder(), state_dim=7, action_dim=7, horizon=4, execute_steps=2)
    batch = {"point_cloud": torch.rand(3, 64, 3), "camera_to_world": torch.eye(4).expand(3, 4, 4), "state": torch.rand(3, 7)}
    policy.state_normalizer.fit(torch.rand(10, 7)), policy.action_normalizer.fit(torch.rand(10, 7))
    assert policy.predict_action_chunk(batch).shape == (3, 4, 7)


def test_pooling_chooses_the_feature_the_head_reads():
    torch.manual_seed(0)
    encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8)
    batch = {"point_cloud": torch.rand(3, 64, 3), "camera_to_world": torch.eye(4).expand(3, 4, 4), "state": torch.rand(3, 4)}
    out = encoder(batch["point_cloud"], batch["camera_to_world"])
    brute_max = torch.stack([torch.stack([t[:, d].max() for d in range(t.shape[1])]) for t in out.tokens])
    expected = {"encoder": out.pooled, "mean": out.tokens.mean(1), "max": brute_max,
                "mean_max": torch.cat([out.tokens.mean(1), brute_max], 1)}
    for pooling, feature in expected.items():
        policy = MLPPolicy(encoder, pooling=pooling, **DIMS).eval()
        policy.state_normalizer.fit(torch.rand(10, 4))
        features = policy.features(batch)
        width = feature.shape[1]
        assert policy.head(features).shape == (3, 1, 4)  # the head was built for this width
        torch.testing.assert_close(features[:, :width], feature)
        torch.testing.assert_close(features[:, width:], policy.state_normalizer(batch["state"]))
    assert not torch.allclose(out.pooled, out.tokens.mean(1))
    with pytest.raises(ValueError, match="pooling must be one of encoder, mean, max, mean_max, none"):
        SingleTaskPolicy(pooling="sum", **DIMS)


def test_keypoints_are_soft_argmaxes_of_the_token_positions():
    """Each keypoint is the mean of the tokens' positions under a softmax of a learned score (brute force
    below); a score that singles out one token puts the keypoint on it; the head reads them beside the
    pooled feature, they follow the cloud when it moves, and the config rebuilds them."""
    torch.manual_seed(0)
    keypoints = TokenKeypoints(embed_dim=5, num_keypoints=3, temperature=np.exp(0.3))
    tokens, positions = torch.randn(2, 7, 5), torch.randn(2, 7, 3)
    brute = torch.zeros(2, 3, 3)
    for b in range(2):
        for k in range(3):
            scores = [(keypoints.score.weight[k] @ tokens[b, t] + keypoints.score.bias[k]) / np.exp(0.3) for t in range(7)]
            weights = torch.softmax(torch.stack(scores), 0)
            brute[b, k] = sum(weights[t] * positions[b, t] for t in range(7))
    torch.testing.assert_close(keypoints(tokens, positions), brute.flatten(1))
    with torch.no_grad():  # keypoint 0 scores feature 0 steeply: it lands on the token where that feature peaks
        keypoints.score.weight.zero_(), keypoints.score.bias.zero_(), keypoints.score.weight[0, 0].fill_(1e3)
    peak = tokens[..., 0].argmax(1)
    torch.testing.assert_close(keypoints(tokens, positions)[:, :3], positions[torch.arange(2), peak])

    encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8)
    batch = {"point_cloud": torch.rand(3, 64, 3), "camera_to_world": torch.eye(4).expand(3, 4, 4), "state": torch.rand(3, 4)}
    policy = MLPPolicy(encoder, pooling="mean_max", keypoints=4, **DIMS).eval()
    policy.state_normalizer.fit(torch.rand(10, 4))
    out = encoder(batch["point_cloud"], batch["camera_to_world"])
    centers, _ = encoder.tokenizer.group(encoder.normalize_points(batch["point_cloud"]))
    torch.testing.assert_close(out.positions, centers)  # a lifted token is where its group's centre is
    features = policy.features(batch)
    assert policy.head(features).shape == (3, 1, 4)
    torch.testing.assert_close(features[:, 384:396], policy.keypoints(out.tokens, out.positions))
    moved = {**batch, "point_cloud": batch["point_cloud"] + torch.tensor([0.05, 0.0, 0.0])}
    assert not torch.allclose(policy.features(moved)[:, 384:396], features[:, 384:396])
    rebuilt = MLPPolicy.from_config(policy.config, encoder)
    rebuilt.load_state_dict(policy.state_dict())
    torch.testing.assert_close(rebuilt.eval().features(batch), features)
    only = MLPPolicy(encoder, pooling="none", keypoints=2, keypoint_temperature=0.1, **DIMS).eval()  # keypoints and state alone
    only.state_normalizer.fit(torch.rand(10, 4))
    assert only.head(only.features(batch)).shape == (3, 1, 4) and only.features(batch).shape == (3, 6 + 4)
    assert MLPPolicy.from_config(only.config, encoder).keypoints.log_temperature.exp().item() == pytest.approx(0.1)
    attention = MLPPolicy(encoder, pooling="none", keypoints=2, keypoint_features=True, **DIMS).eval()  # attention pooling
    attention.state_normalizer.fit(torch.rand(10, 4))
    weights = torch.softmax(attention.keypoints.score(out.tokens), dim=1)  # B T K, temperature 1
    values = torch.cat([out.positions, out.tokens], -1)  # each keypoint: where, then what, under its softmax
    attended = torch.stack([(weights[:, :, k, None] * values).sum(1) for k in range(2)], 1)
    torch.testing.assert_close(attention.features(batch)[:, :-4], attended.flatten(1))
    assert attention.features(batch).shape == (3, 2 * (3 + 192) + 4)
    assert MLPPolicy.from_config(attention.config, encoder).keypoints.with_features
    with pytest.raises(ValueError, match="keypoint_features needs keypoints"):
        MLPPolicy(encoder, keypoint_features=True, **DIMS)
    with pytest.raises(ValueError, match="pooling 'none' leaves the head only the state"):
        MLPPolicy(encoder, pooling="none", **DIMS)
    pointnet = PointNetEncoder()(batch["point_cloud"])
    torch.testing.assert_close(pointnet.positions, PointNetEncoder().workspace(batch["point_cloud"]))
    with pytest.raises(ValueError, match="keypoints must be >= 0"):
        MLPPolicy(encoder, keypoints=-1, **DIMS)
    with pytest.raises(ValueError, match="image patches have no 3D position"):
        MLPPolicy(LiftedPointEncoder(depth=1, image_path=True), observation="rgb", keypoints=2, **DIMS)


def test_zero_initialised_keypoints_start_on_every_token_and_part_at_the_first_step():
    """With ``keypoint_zero_init`` every keypoint starts at the tokens' centroid and mean token, at any
    temperature; one step of the head's loss moves each off it and apart from the others (the head's
    weights for each differ); the config rebuilds the setting, and it needs keypoints."""
    torch.manual_seed(0)
    encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8)
    policy = MLPPolicy(encoder, pooling="none", keypoints=3, keypoint_temperature=0.1, keypoint_features=True,
                       keypoint_zero_init=True, **DIMS)
    tokens, positions = torch.randn(4, 7, 192), torch.randn(4, 7, 3)
    start = policy.keypoints(tokens, positions).view(4, 3, 195)
    for k in range(3):
        torch.testing.assert_close(start[:, k], torch.cat([positions, tokens], -1).mean(1))
    head = torch.nn.Linear(policy.keypoints.out_dim, 1)
    (head(policy.keypoints(tokens, positions)) - positions[:, 2, :1]).square().mean().backward()
    torch.optim.SGD(policy.keypoints.parameters(), lr=1e-3).step()
    moved = policy.keypoints(tokens, positions).view(4, 3, 195)
    assert not torch.allclose(moved, start, atol=1e-4)
    assert not torch.allclose(moved[:, 0], moved[:, 1], atol=1e-4)
    assert MLPPolicy.from_config(policy.config, encoder).keypoints.zero_init
    assert not MLPPolicy(encoder, pooling="none", keypoints=3, **DIMS).keypoints.zero_init
    with pytest.raises(ValueError, match="keypoint_zero_init needs keypoints"):
        MLPPolicy(encoder, keypoint_zero_init=True, **DIMS)


def test_the_token_pointnet_reads_where_the_marked_token_is_which_pooling_cannot():
    """TokenPointNet is the max over tokens of one shared MLP (brute force, one token at a time), blind to
    the tokens' order and not to their positions; trained on sets where one token is marked, it learns
    the marked token's position, which a linear map of the mean-pooled tokens and positions cannot."""
    torch.manual_seed(0)
    readout = TokenPointNet(embed_dim=4, width=32)
    tokens, positions = torch.randn(2, 9, 4), torch.randn(2, 9, 3)
    brute = torch.stack([torch.stack([readout.mlp(torch.cat([tokens[b, t], positions[b, t]])[None])[0]
                                      for t in range(9)]).amax(0) for b in range(2)])
    torch.testing.assert_close(readout(tokens, positions), brute)
    order = torch.randperm(9)
    torch.testing.assert_close(readout(tokens[:, order], positions[:, order]), readout(tokens, positions))
    assert not torch.allclose(readout(tokens, positions + torch.tensor([0.3, 0.0, 0.0])), readout(tokens, positions))

    sets, size = 512, 12
    tokens, positions = torch.zeros(sets, size, 4), torch.rand(sets, size, 3) * 2 - 1
    marked = torch.randint(size, (sets,))
    tokens[torch.arange(sets), marked, 0] = 1.0
    target = positions[torch.arange(sets), marked, :1]  # the marked token's x

    def fitted_error(features, parameters: list, width: int) -> float:
        """The training MSE / variance of a linear head on ``features()`` (B, width), fitted with ``parameters``."""
        head = torch.nn.Linear(width, 1)
        optimizer = torch.optim.Adam([*parameters, *head.parameters()], lr=3e-3)
        for _ in range(400):
            optimizer.zero_grad()
            loss = (head(features()) - target).square().mean()
            loss.backward()
            optimizer.step()
        return loss.item() / target.var().item()

    readout = TokenPointNet(4, 32)
    assert fitted_error(lambda: readout(tokens, positions), list(readout.parameters()), 32) < 0.1
    mean_pooled = torch.cat([tokens, positions], -1).mean(1)
    assert fitted_error(lambda: mean_pooled, [], 7) > 0.5

    encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8)  # the policy reads it after the pooled feature
    batch = {"point_cloud": torch.rand(3, 64, 3), "camera_to_world": torch.eye(4).expand(3, 4, 4), "state": torch.rand(3, 4)}
    policy = MLPPolicy(encoder, pooling="none", token_pointnet=16, **DIMS).eval()
    policy.state_normalizer.fit(torch.rand(10, 4))
    out = encoder(batch["point_cloud"], batch["camera_to_world"])
    torch.testing.assert_close(policy.observed(out), policy.token_pointnet(out.tokens, out.positions))
    rebuilt = MLPPolicy.from_config(policy.config, encoder)
    rebuilt.load_state_dict(policy.state_dict())
    torch.testing.assert_close(rebuilt.eval().features(batch), policy.features(batch))
    with pytest.raises(ValueError, match="token_pointnet must be >= 0"):
        MLPPolicy(encoder, token_pointnet=-1, **DIMS)


def test_the_policy_owns_its_normalisers_fits_them_once_and_records_its_data(small_store_dir):
    """The data module gives the sizes and the training frames; the policy fits its normalisers on them
    once (a resumed or second fit keeps the checkpoint's), records the stores' settings and tasks, and
    its config rebuilds it."""
    dm = datamodule(small_store_dir)
    dm.setup("fit")
    policy = MLPPolicy(PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), dm.state_dim, dm.action_dim, horizon=2)
    states, actions = dm.training_frames()
    policy.adopt_data(states, actions, dm.observation_settings(), list(dm.tasks))
    torch.testing.assert_close(policy.action_normalizer.low, actions.min(0).values)
    torch.testing.assert_close(policy.state_normalizer.high, states.max(0).values)
    policy.adopt_data(states * 2, actions * 2, dm.observation_settings(), list(dm.tasks))
    torch.testing.assert_close(policy.action_normalizer.low, actions.min(0).values)
    assert policy.trained_tasks == ["reach"] and policy.env_kwargs() == {**dm.observation_settings(), "rgb": False}
    assert MLPPolicy.from_config(policy.config, policy.encoder).config == policy.config


def test_precise_batch_norm_gives_validation_the_final_weights_statistics(small_store_dir, tmp_path):
    """The head's first BatchNorm normalises the encoder feature: after PreciseBatchNorm its running
    mean is the mean of its inputs over the training set under the final weights (brute force), and
    validation already sees those statistics."""

    class RunningMeanAtValidation(Callback):
        def on_validation_epoch_start(self, trainer, pl_module):
            self.seen = pl_module.policy.head.mlp[1].running_mean.clone()

    dm = datamodule(small_store_dir, val_episodes=0.5)
    dm.setup("fit")
    n = len(dm.train_dataset)
    dm.batch_size = max(b for b in range(2, 17) if n % b == 0)  # the batches partition the training set

    def fit(*callbacks) -> tuple[MLPPolicy, torch.Tensor]:
        """The policy after 2 epochs, and the mean input of its first BatchNorm over the training set."""
        torch.manual_seed(0)
        module = SingleTaskPolicy(horizon=2, lr=1e-2, **DIMS)
        Trainer(accelerator="cpu", max_epochs=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                enable_model_summary=False, default_root_dir=tmp_path, num_sanity_val_steps=0,
                callbacks=list(callbacks)).fit(module, datamodule=dm)
        policy = module.policy
        with torch.no_grad():
            batch = next(iter(torch.utils.data.DataLoader(dm.train_dataset, batch_size=n)))
            return policy, policy.head.mlp[0](policy.eval().features(batch)).mean(0)

    probe = RunningMeanAtValidation()
    policy, reference = fit(PreciseBatchNorm(num_batches=1000), probe)
    torch.testing.assert_close(policy.head.mlp[1].running_mean, reference, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(probe.seen, policy.head.mlp[1].running_mean)
    lagging, reference = fit()  # momentum 0.1 over a few batches, what the callback replaces
    assert not torch.allclose(lagging.head.mlp[1].running_mean, reference, rtol=1e-2, atol=1e-3)
    with pytest.raises(ValueError, match="num_batches must be >= 1"):
        PreciseBatchNorm(num_batches=0)


def test_fit_refuses_a_lifted_encoder_whose_workspace_is_not_the_stores_crop_box(small_store_dir, tmp_path):
    """The encoder's features are in its workspace units: stores cropped to another box are refused at
    setup, naming both boxes; the same encoder with the stores' box trains."""
    store = DemoStore.open(store_path(small_store_dir, "reach"))
    crop_min, crop_max = store.attrs["crop_box"]["min"], store.attrs["crop_box"]["max"]

    def fit(workspace_max) -> None:
        encoder = LiftedPointEncoder(depth=1, num_groups=8, group_size=8, workspace_min=tuple(crop_min), workspace_max=workspace_max)
        Trainer(accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
                enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path).fit(
            SingleTaskPolicy(encoder=encoder, horizon=2, **DIMS), datamodule=datamodule(small_store_dir))

    with pytest.raises(ValueError, match=r"encoder workspace_min=.*workspace_max=\[.*2\.0\] differ from the stores' crop box crop_min="):
        fit((crop_max[0], crop_max[1], 2.0))
    fit(tuple(crop_max))


def test_cosine_schedule_decays_the_learning_rate_to_zero_over_the_fit(small_store_dir, tmp_path):
    """lr_schedule "cosine" starts at lr and ends near 0 at the fit's last batch; "constant" keeps lr."""

    class LearningRates(Callback):
        def __init__(self):
            self.seen = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.seen.append(trainer.optimizers[0].param_groups[0]["lr"])

    def rates(schedule: str) -> list[float]:
        recorder = LearningRates()
        Trainer(accelerator="cpu", max_epochs=2, limit_train_batches=4, limit_val_batches=0, logger=False,
                enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                default_root_dir=tmp_path, callbacks=[recorder]).fit(SingleTaskPolicy(horizon=2, lr=1e-2, lr_schedule=schedule, **DIMS),
                                          datamodule=datamodule(small_store_dir, batch_size=8))
        return recorder.seen

    cosine, constant = rates("cosine"), rates("constant")
    assert len(cosine) == len(constant) == 8
    assert cosine[0] == pytest.approx(1e-2) and cosine[-1] < 0.1 * 1e-2
    assert all(later <= earlier for earlier, later in zip(cosine, cosine[1:]))
    assert constant == [pytest.approx(1e-2)] * len(constant)
    with pytest.raises(ValueError, match="lr_schedule must be one of constant, cosine, got 'step'"):
        SingleTaskPolicy(lr_schedule="step", **DIMS)


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_encoder_lr_scale_moves_the_encoder_slower_than_the_head(small_store_dir, tmp_path, schedule):
    """Adam's first step moves every weight by its group's lr (m / sqrt(v) = +-1): the encoder's by
    lr * encoder_lr_scale, the head's by lr."""
    torch.manual_seed(0)
    module = SingleTaskPolicy(horizon=2, lr=1e-2, lr_schedule=schedule, encoder_lr_scale=0.1, **DIMS)
    before = {name: p.detach().clone() for name, p in module.policy.named_parameters()}
    Trainer(accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
            enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path).fit(
        module, datamodule=datamodule(small_store_dir, batch_size=8))
    steps = {name: (p.detach() - before[name]).abs() for name, p in module.policy.named_parameters()}
    moved = {name: step[step > 0] for name, step in steps.items() if (step > 0).any()}
    encoder = torch.cat([s for name, s in moved.items() if name.startswith("encoder.")])
    head = torch.cat([s for name, s in moved.items() if not name.startswith("encoder.")])
    assert encoder.numel() and head.numel()
    assert encoder.median() == pytest.approx(1e-3, rel=0.01) and head.median() == pytest.approx(1e-2, rel=0.01)
    with pytest.raises(ValueError, match="encoder_lr_scale must be > 0"):
        SingleTaskPolicy(encoder_lr_scale=0.0, **DIMS)


def test_rollout_callback_logs_to_tensorboard(small_store_dir, tmp_path):
    policy = SingleTaskPolicy(horizon=2, **DIMS)
    callback = RolloutEvaluation(every_n_epochs=1, episodes=1, max_steps=10, workers=0, run_at_fit_end=False)
    trainer = Trainer(accelerator="cpu", max_epochs=1, limit_train_batches=2, logger=TensorBoardLogger(tmp_path, name="tb"),
                      enable_checkpointing=False, enable_progress_bar=False, callbacks=[callback])
    trainer.fit(policy, datamodule=datamodule(small_store_dir))
    events = EventAccumulator(str(tmp_path / "tb/version_0")).Reload()
    scalars = events.Tags()["scalars"]
    assert {"rollout/success_mean", "rollout/success/reach", "rollout/best_success_mean"} <= set(scalars)
    assert "rollout/video/reach" in events.Tags()["images"]
    assert callback.best_epoch == 0


def test_metaworld_harness_scores_our_policy(trained):
    from metaworld.evaluation import evaluation

    policy, _ = trained
    envs = make_vector_env([TASK], envs_per_task=2, max_steps=15, **policy.env_kwargs())
    mean_success, mean_return, per_task, returns = evaluation(MetaWorldAgent(policy), envs, num_episodes=2)
    envs.close()
    assert set(per_task) == {f"{TASK}-v3"} and 0.0 <= mean_success <= 1.0  # MetaWorld's own task names
    assert len(returns[f"{TASK}-v3"]) == 2


@pytest.mark.parametrize("config", sorted((ROOT / "configs/policy").glob("*.yaml")), ids=lambda p: p.stem)
def test_policy_presets_keep_a_resumable_last_checkpoint_every_epoch(config, tmp_path):
    """``--ckpt_path last`` resumes a killed fit from its last finished epoch, not from scratch."""
    import yaml
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.demos.boring_classes import BoringModel

    specs = [c["init_args"] for c in yaml.safe_load(config.read_text())["trainer"]["callbacks"]
             if c["class_path"].endswith("ModelCheckpoint") and c["init_args"].get("save_last")]
    assert specs, f"{config.name} has no ModelCheckpoint with save_last"
    seen = []

    class Watch(BoringModel):
        def on_train_epoch_start(self) -> None:  # after the previous epoch's checkpoint callbacks ran
            seen.append((tmp_path / "last.ckpt").exists())

    trainer = Trainer(max_epochs=3, limit_train_batches=2, limit_val_batches=0, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, callbacks=[ModelCheckpoint(dirpath=tmp_path, **specs[0])])
    trainer.fit(Watch())
    assert seen == [False, True, True]
    assert torch.load(tmp_path / "last.ckpt", weights_only=False)["epoch"] == 2
