"""The console script's error behaviour: bad input gets one line naming the field, exit code 2."""

from __future__ import annotations

import sys

import pytest

from lift3dvla.cli import main
from lift3dvla.parsing.lightning import condensed_parse_error

FIT = ["fit", "-c", "configs/policy/mlp-cpu.yaml", "--trainer.max_steps", "1"]


def on_store(store_dir) -> list[str]:
    """``fit`` on a real store: a policy is built for its data's sizes, read from the stores first."""
    return [*FIT, "--data.init_args.data_dir", str(store_dir), "--data.init_args.tasks", "reach", "--data.init_args.num_points", "64"]


def test_condensed_parse_error_names_the_innermost_field():
    message = ('Parser key "model":\n  Does not validate against any of the Union subtypes\n  Errors:\n'
               '    - Problem with given class_path \'x\':\n        Parser key "pooling":\n'
               "          Expected a typing.Literal['encoder', 'mean']. Got value: foo\n    - Expected a NoneType")
    assert condensed_parse_error(message) == "pooling: Expected a typing.Literal['encoder', 'mean']. Got value: foo"
    assert condensed_parse_error("unrecognized arguments: --x") == "unrecognized arguments: --x"


@pytest.mark.parametrize(
    "args,phrase",
    [
        (["--model.init_args.pooling", "foo"], "lift3dvla fit: pooling: Expected a typing.Literal['encoder', 'mean', 'max', 'mean_max', 'none']"),
        (["--model.init_args.encoder_trainable", "most"], "lift3dvla fit: encoder_trainable: Expected a typing.Literal"),
        (["--model.init_args.execute_steps", "3"], "lift3dvla fit: execute_steps must be in [1, horizon=1], got 3"),
        (["--model.init_args.encoder_path", "no/such/encoder.pt"], "lift3dvla fit: encoder file no/such/encoder.pt does not exist"),
        (["--data.init_args.data_dir", "no/such/dir"], "lift3dvla fit: no/such/dir/reach.zarr is not a zarr store"),
    ],
)
def test_fit_refuses_bad_settings_in_one_line(args, phrase, small_store_dir, capsys, monkeypatch):
    monkeypatch.delenv("LIFT3DVLA_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])  # LightningCLI warns when given args beside pytest's argv
    code = main([*on_store(small_store_dir), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err and err[-1].startswith(phrase), err[-3:]
    assert "Traceback" not in "\n".join(err) and len(err) <= 2, err


def test_debug_shows_the_traceback(small_store_dir, monkeypatch):
    monkeypatch.setenv("LIFT3DVLA_DEBUG", "1")
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    with pytest.raises(ValueError, match="execute_steps"):
        main([*on_store(small_store_dir), "--model.init_args.execute_steps", "3"])


def _eval(args: list[str], capsys) -> tuple[int, list[str]]:
    return main(["eval", *args]), capsys.readouterr().err.strip().splitlines()


def test_eval_refuses_an_out_it_could_not_write_before_any_rollout(reach_policy, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    code, err = _eval(["--ckpt", str(reach_policy), "--out", str(tmp_path / "afile" / "eval.json")], capsys)
    assert code == 2 and "--out: folder" in err[-1] and "cannot be created" in err[-1], err
    code, err = _eval(["--ckpt", str(reach_policy), "--video-dir", str(tmp_path / "afile" / "gifs"), "--out", str(tmp_path / "e.json")], capsys)
    assert code == 2 and "--video-dir: folder" in err[-1], err
    assert not (tmp_path / "e.json").exists()


def test_eval_refuses_tasks_the_policy_was_not_trained_on_unless_allowed(reach_policy, tmp_path, capsys):
    out = tmp_path / "e.json"
    code, err = _eval(["--ckpt", str(reach_policy), "--tasks", "button-press", "--out", str(out)], capsys)
    assert code == 2 and "button-press not among the policy's training tasks (reach)" in err[-1], err
    code, err = _eval(["--ckpt", str(reach_policy), "--tasks", "button-press", "--allow-untrained-tasks", "--episodes", "1",
                       "--workers", "0", "--max-steps", "2", "--out", str(out), "--no-progress"], capsys)
    assert code == 0 and out.exists(), err


def test_sweep_report_never_prints_a_password_nor_creates_storage(tmp_path, capsys):
    code = main(["sweep-report", "some-study", "--storage", "postgresql://u:secretpw@127.0.0.1:1/db"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot reach the storage" in err and "secretpw" not in err and "***" in err, err
    missing = tmp_path / "nowhere" / "optuna.db"
    code = main(["sweep-report", "some-study", "--storage", f"sqlite:///{missing}"])
    err = capsys.readouterr().err
    assert code == 2 and "no such database file" in err, err
    assert not missing.parent.exists()
