"""Policy checkpoints written before the policies left ``lift3dvla.training`` (format 1, issue #16) load,
act as they did, evaluate and resume; ones that cannot be converted are refused with one line.

The format-1 files are written by the code of commit de613c3 itself (``git archive``, run in a
subprocess by ``tests/helpers/write_format1_checkpoints.py``), so nothing binary is kept in the repository;
without git or that commit the test that needs them is skipped. A hand-built format-1 file (the keys
and hyperparameters laid out the old way) is checked everywhere.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Trainer

from lift3dvla.data import ActionChunkDataModule
from lift3dvla.evaluation import evaluate, load_policy
from lift3dvla.evaluation.loading import read_policy_checkpoint
from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
from lift3dvla.models.language import LLMConfig
from lift3dvla.models.vla import ActionLayersConfig
from lift3dvla.policies import POLICY_FORMAT, MLPPolicy, VLAPolicy
from lift3dvla.training import LayerwiseVLA, SingleTaskPolicy
from lift3dvla.training.optim import AdamWConfig

ROOT = Path(__file__).resolve().parents[1]
FORMAT1_COMMIT = "de613c3"  # the last commit that wrote format-1 policy checkpoints


def datamodule(store_dir) -> ActionChunkDataModule:
    return ActionChunkDataModule(str(store_dir), "reach", batch_size=8, num_points=64, horizon=2, val_episodes=0.0)


@pytest.fixture(scope="module")
def format1(small_store_dir, tmp_path_factory) -> Path:
    """mlp.ckpt and vla.ckpt written by the format-1 code, with the batch and actions it predicted."""
    git = shutil.which("git")
    has_commit = git and subprocess.run([git, "-C", str(ROOT), "cat-file", "-e", f"{FORMAT1_COMMIT}^{{commit}}"],
                                        capture_output=True).returncode == 0
    if not has_commit:
        pytest.skip(f"writing format-1 checkpoints needs git and commit {FORMAT1_COMMIT} (the code that wrote them)")
    out = tmp_path_factory.mktemp("format1")
    code = out / "code"
    code.mkdir()
    archive = subprocess.run([git, "-C", str(ROOT), "archive", FORMAT1_COMMIT, "lift3dvla"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(code)], input=archive.stdout, check=True)
    env = {**os.environ, "PYTHONPATH": str(code)}  # that code alone, not this checkout
    result = subprocess.run([sys.executable, str(ROOT / "tests/helpers/write_format1_checkpoints.py"), str(small_store_dir), str(out)],
                            cwd=out, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


@pytest.mark.slow  # trains with the old code in a subprocess; in make test: the hand-built file below
@pytest.mark.parametrize("name, cls", [("mlp", MLPPolicy), ("vla", VLAPolicy)])
def test_format1_checkpoints_load_act_as_they_did_and_resume(format1, name, cls, small_store_dir, tmp_path):
    path = format1 / f"{name}.ckpt"
    old = torch.load(path, weights_only=True)
    assert "policy_format" not in old and old["policy_class"].startswith("lift3dvla.training.")  # really format 1
    reference = torch.load(format1 / f"{name}.reference.pt", weights_only=True)
    policy = load_policy(path)
    assert isinstance(policy, cls) and policy.trained_tasks == reference["trained_tasks"] == ["reach"]
    policy.reset()
    # The MLP's actions to the bit; the VLA's to float rounding: its cached DDIM steps now run through
    # PrefixCache, whose sums are ordered unlike transformers' DynamicCache pass (~3e-8 apart here).
    tolerance = dict(rtol=0, atol=0) if cls is MLPPolicy else dict(rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        torch.testing.assert_close(policy.predict_action_chunk(reference["batch"]), reference["actions"], **tolerance)
    assert policy.env_kwargs()["num_points"] == 64
    # Resuming: the LightningModule remaps the old keys (on_load_checkpoint); at the checkpoint's own step
    # the fit stops at once, with the file's weights, normalisers included.
    if cls is MLPPolicy:
        module = SingleTaskPolicy(4, 4, encoder=PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), hidden_dim=32, horizon=2)
    else:
        module = LayerwiseVLA(4, 4, encoder=LiftedPointEncoder(depth=1, num_groups=8, group_size=8, trainable="none"),
                              llm=LLMConfig(layers=2, width=32, heads=2), action_layers=ActionLayersConfig(2, 1), horizon=2,
                              optimizer=AdamWConfig(lr=1e-3))
    Trainer(accelerator="cpu", max_steps=old["global_step"], logger=False, enable_checkpointing=False, enable_progress_bar=False,
            enable_model_summary=False, default_root_dir=tmp_path).fit(module, datamodule=datamodule(small_store_dir), ckpt_path=path)
    resumed = module.policy.state_dict()
    assert all(torch.equal(value, resumed[key]) for key, value in policy.state_dict().items())


@pytest.mark.slow
def test_a_format1_checkpoint_evaluates(format1):
    results = evaluate(str(format1 / "mlp.ckpt"), ["reach"], [0], 1, workers=0, max_steps=3, progress=False)
    assert [(r.task, r.steps, r.error) for r in results] == [("reach", 3, None)]


def _as_format1(checkpoint: dict) -> dict:
    """Today's checkpoint of an MLP policy laid out as format 1 wrote it, by hand: the LightningModule's
    class, the fit's record among the hyperparameters, the weights without the ``policy.`` prefix."""
    config = checkpoint["policy_config"]
    hparams = {**checkpoint["hyper_parameters"], "env": config["env"], "trained_tasks": config["trained_tasks"]}
    kept = {k: v for k, v in checkpoint.items() if k not in ("policy_format", "policy_config")}
    return {**kept, "policy_class": "lift3dvla.training.policy.SingleTaskPolicy", "hyper_parameters": hparams,
            "state_dict": {k.removeprefix("policy."): v for k, v in checkpoint["state_dict"].items()}}


def test_a_hand_built_format1_checkpoint_converts_and_one_that_cannot_is_refused(reach_policy, tmp_path):
    checkpoint = torch.load(reach_policy, weights_only=True)
    assert checkpoint["policy_format"] == POLICY_FORMAT and all(k.startswith("policy.") for k in checkpoint["state_dict"])
    old = _as_format1(checkpoint)
    torch.save(old, tmp_path / "old.ckpt")
    converted = read_policy_checkpoint(tmp_path / "old.ckpt")
    assert converted["policy_config"] == checkpoint["policy_config"]
    assert converted["state_dict"].keys() == checkpoint["state_dict"].keys()
    batch = {"point_cloud": torch.rand(2, 64, 3), "camera_to_world": torch.eye(4).expand(2, 4, 4), "state": torch.rand(2, 4)}
    torch.testing.assert_close(load_policy(tmp_path / "old.ckpt").predict_action_chunk(batch),
                               load_policy(reach_policy).predict_action_chunk(batch), rtol=0, atol=0)

    torch.save({k: v for k, v in old.items() if k != "hyper_parameters"}, tmp_path / "bare.ckpt")
    with pytest.raises(ValueError) as error:
        load_policy(tmp_path / "bare.ckpt")
    message = str(error.value)
    assert "\n" not in message and str(tmp_path / "bare.ckpt") in message and "save it again" in message, message
    torch.save({**checkpoint, "policy_format": "lift3dvla.policy/9"}, tmp_path / "future.ckpt")
    with pytest.raises(ValueError, match="policy_format 'lift3dvla.policy/9' is not 'lift3dvla.policy/2': written by another"):
        load_policy(tmp_path / "future.ckpt")
