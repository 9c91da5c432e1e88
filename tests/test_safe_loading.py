"""No file a user hands us runs code when loaded, and damaged files get one-line messages naming them."""

from __future__ import annotations

import os
import sys

import pytest
import torch

from lift3dvla.evaluation import evaluate, load_encoder, load_policy
from lift3dvla.models import LiftedPointEncoder, load_lifted_encoder
from lift3dvla.training import SingleTaskPolicy

TINY = {"depth": 1, "num_groups": 8, "group_size": 8}


class _Marker:
    """Unpickling this would run ``touch PATH``: what a crafted checkpoint does."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


@pytest.fixture
def evil(tmp_path):
    """A policy checkpoint and an encoder export that each carry a code-running object."""
    marker = tmp_path / "ran"
    policy = {"policy_class": "lift3dvla.training.policy.SingleTaskPolicy",
              "encoder_class": "lift3dvla.models.pointnet.PointNetEncoder", "state_dict": {}, "hyper_parameters": _Marker(str(marker))}
    torch.save(policy, tmp_path / "evil.ckpt")
    torch.save({"format": "lift3dvla.encoder/1", "config": _Marker(str(marker)), "state_dict": {}}, tmp_path / "evil.pt")
    return tmp_path / "evil.ckpt", tmp_path / "evil.pt", marker


def test_crafted_files_are_refused_by_every_loader_and_run_nothing(evil):
    checkpoint, export, marker = evil
    for load, path in [(load_policy, checkpoint), (load_encoder, export), (load_encoder, checkpoint),
                       (load_lifted_encoder, export), (lambda p: SingleTaskPolicy(4, 4, encoder_path=str(p)), export)]:
        with pytest.raises(ValueError, match="could run code: refused"):
            load(path)
    with pytest.raises(ValueError, match="could run code: refused"):  # the rollout workers' checkpoint
        evaluate(str(checkpoint), ["reach"], [0], 1, workers=1, progress=False)
    assert not marker.exists()


def test_eval_and_fit_clis_refuse_crafted_files_and_run_nothing(evil, small_store_dir, tmp_path, capsys, monkeypatch):
    from lift3dvla.cli import main

    checkpoint, export, marker = evil
    assert main(["eval", "--ckpt", str(checkpoint), "--tasks", "reach", "--out", str(tmp_path / "e.json")]) == 2
    assert "could run code: refused" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])  # LightningCLI warns when given args beside pytest's argv
    code = main(["fit", "--model", "lift3dvla.training.SingleTaskPolicy", "--model.init_args.encoder_path", str(export),
                 "--data", "lift3dvla.data.ActionChunkDataModule", "--data.init_args.data_dir", str(small_store_dir),
                 "--data.init_args.tasks", "reach", "--trainer.max_steps", "1", "--trainer.default_root_dir", str(tmp_path / "fit")])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("lift3dvla fit: encoder file") and "could run code: refused" in last, last
    assert not marker.exists() and not (tmp_path / "e.json").exists()


def test_policy_classes_come_from_an_allow_list_not_from_the_file(tmp_path):
    path = tmp_path / "foreign.ckpt"
    torch.save({"policy_class": "os.system", "encoder_class": "lift3dvla.models.pointnet.PointNetEncoder", "state_dict": {}}, path)
    with pytest.raises(ValueError, match="policy_class 'os.system' is not one of lift3dvla.policies"):
        load_policy(path)
    torch.save({"encoder_class": "subprocess.Popen", "encoder_config": {}, "state_dict": {}}, path)
    with pytest.raises(ValueError, match="encoder class 'subprocess.Popen' is not one of"):
        load_encoder(path)


@pytest.mark.parametrize("kind", ["empty", "random", "text", "truncated", "a list", "foreign dict"])
def test_damaged_or_foreign_files_get_one_line_messages_naming_them(tmp_path, kind):
    path = tmp_path / "file.pt"
    good = tmp_path / "good.pt"
    LiftedPointEncoder(**TINY).save_export(good)
    content = {
        "empty": b"", "random": os.urandom(4096), "text": b"model: lift3d\n", "truncated": good.read_bytes()[:2000],
    }
    if kind in content:
        path.write_bytes(content[kind])
    else:
        torch.save([1, 2] if kind == "a list" else {"weights": torch.zeros(2)}, path)
    for load in (load_policy, load_encoder, load_lifted_encoder):
        with pytest.raises(ValueError) as error:
            load(path)
        message = str(error.value)
        assert str(path) in message and "\n" not in message, message
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_encoder(tmp_path / "missing.pt")


def test_an_export_whose_config_or_weights_do_not_fit_is_named(tmp_path):
    encoder = LiftedPointEncoder(**TINY)
    export = encoder.export()
    torch.save({**export, "config": {**export["config"], "no_such_field": 1}}, tmp_path / "config.pt")
    with pytest.raises(ValueError, match="its config does not build a LiftedPointEncoder"):
        load_encoder(tmp_path / "config.pt")
    state = dict(export["state_dict"])
    state.pop(next(iter(state)))
    torch.save({**export, "state_dict": state}, tmp_path / "weights.pt")
    with pytest.raises(ValueError, match="weights do not match their own config"):
        load_encoder(tmp_path / "weights.pt")
    encoder.save_export(tmp_path / "encoder.pt")
    loaded = load_lifted_encoder(tmp_path / "encoder.pt", lora_rank=2, trainable="lora")
    assert loaded.training and loaded.config["lora_rank"] == 2
    assert {n for n, p in loaded.named_parameters() if p.requires_grad} == {n for n, _ in loaded.named_parameters() if "lora_" in n}

