"""The console script's error behaviour: bad input gets one line naming the field, exit code 2."""

from __future__ import annotations

import sys

import pytest

from lift3dvla.cli import main
from lift3dvla.cli.lightning import condensed_parse_error

FIT = ["fit", "-c", "configs/policy/mlp-cpu.yaml", "--trainer.max_steps", "1"]


def test_condensed_parse_error_names_the_innermost_field():
    message = ('Parser key "model":\n  Does not validate against any of the Union subtypes\n  Errors:\n'
               '    - Problem with given class_path \'x\':\n        Parser key "pooling":\n'
               "          Expected a typing.Literal['encoder', 'mean']. Got value: foo\n    - Expected a NoneType")
    assert condensed_parse_error(message) == "pooling: Expected a typing.Literal['encoder', 'mean']. Got value: foo"
    assert condensed_parse_error("unrecognized arguments: --x") == "unrecognized arguments: --x"


@pytest.mark.parametrize(
    "args,phrase",
    [
        (["--model.init_args.pooling", "foo"], "lift3dvla fit: pooling: Expected a typing.Literal['encoder', 'mean', 'max', 'mean_max']"),
        (["--model.init_args.encoder_trainable", "most"], "lift3dvla fit: encoder_trainable: Expected a typing.Literal"),
        (["--model.init_args.execute_steps", "3"], "lift3dvla fit: execute_steps must be in [1, horizon=1], got 3"),
        (["--model.init_args.encoder_path", "no/such/encoder.pt"], "lift3dvla fit: encoder file no/such/encoder.pt does not exist"),
        (["--data.init_args.data_dir", "no/such/dir"], "lift3dvla fit: no/such/dir/button-press.zarr is not a zarr store"),
    ],
)
def test_fit_refuses_bad_settings_in_one_line(args, phrase, capsys, monkeypatch):
    monkeypatch.delenv("LIFT3DVLA_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])  # LightningCLI warns when given args beside pytest's argv
    try:
        code = main([*FIT, *args])
    except SystemExit as exit_:  # the argument parser exits itself
        code = exit_.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err and err[-1].startswith(phrase), err[-3:]
    assert "Traceback" not in "\n".join(err) and len(err) <= 2, err


def test_debug_shows_the_traceback(monkeypatch):
    monkeypatch.setenv("LIFT3DVLA_DEBUG", "1")
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    with pytest.raises(ValueError, match="execute_steps"):
        main([*FIT, "--model.init_args.execute_steps", "3"])
