"""The bad-input catalogue: one row per bad input a user may give a command, with the exit code and a
phrase its one-line message must hold. Every row runs in-process and must fail before any long work
(no rollout, no training step, no trial): each command's checks come first."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_import import bad_import_files

from lift3dvla.cli import main

COLLECT = ["collect", "--tasks", "reach", "--episodes", "1", "--num-points", "64", "--no-rgb", "--no-progress", "--out", "{tmp}/c"]
FIT = ["fit", "-c", "configs/policy/mlp-cpu.yaml", "--trainer.max_steps", "1", "--data.init_args.data_dir", "{store}",
       "--data.init_args.tasks", "reach", "--data.init_args.num_points", "64", "--trainer.logger", "false",
       "--trainer.callbacks", "[]"]
GCMAE = ["fit", "-c", "configs/gcmae/cpu.yaml", "--trainer.max_steps", "1", "--data.init_args.data_dir", "{store}",
         "--data.init_args.tasks", "reach", "--data.init_args.num_points", "64", "--trainer.logger", "false",
         "--trainer.callbacks", "[]"]
IMPORT = ["--task", "cube", "--out", "{tmp}/imp", "--camera-convention", "opencv", "--no-progress",
          "--crop-min", "-1,-1,-1", "--crop-max", "1,1,1"]
EVAL = ["eval", "--workers", "0", "--no-progress", "--out", "{tmp}/eval.json"]
PROBE = ["probe", "--encoder", "fresh", "--data-dir", "{store}", "--tasks", "reach"]
SWEEP = ["sweep", "sweeps/mask_ratio.yaml", "--dry-run", "--storage", "sqlite:///{tmp}/optuna.db"]

CATALOGUE = [  # (id, argv, exit code, phrase of the last stderr line)
    # collect
    ("collect-unknown-task", ["collect", "--tasks", "reach,nosuch", "--episodes", "1", "--out", "{tmp}/c"], 2, "nosuch"),
    ("collect-zero-episodes", [*COLLECT, "--episodes", "0"], 2, "--episodes"),
    ("collect-negative-seed", [*COLLECT, "--seed", "-1"], 2, "--seed"),
    ("collect-zero-points", [*COLLECT, "--num-points", "0"], 2, "--num-points"),
    ("collect-two-crop-values", [*COLLECT, "--crop-min", "0,0"], 2, "--crop-min"),
    ("collect-crop-not-numbers", [*COLLECT, "--crop-max", "a,b,c"], 2, "--crop-max"),
    ("collect-empty-crop-box", [*COLLECT, "--crop-min", "0,0,1", "--crop-max", "1,1,0"], 2, "--crop-min"),
    ("collect-unknown-camera", [*COLLECT, "--camera", "nosuch"], 2, "camera 'nosuch' is not in this model"),
    ("collect-zero-workers", [*COLLECT, "--workers", "0"], 2, "--workers"),
    ("collect-zero-max-steps", [*COLLECT, "--max-steps", "0"], 2, "--max-steps"),
    ("collect-zero-success-hold", [*COLLECT, "--success-hold", "0"], 2, "--success-hold"),
    ("collect-out-is-a-file", [*COLLECT, "--out", "{text}"], 2, "text.ckpt"),
    ("collect-other-settings-than-store", [*COLLECT, "--out", "{store}", "--num-points", "128"], 2, "num_points"),
    ("collect-episodes-not-a-number", [*COLLECT, "--episodes", "many"], 2, "--episodes"),
    # import (each refused before anything is written: the test checks {tmp}/imp stays absent)
    ("import-depth-intrinsics-mismatch", ["import", "{intrinsics_of_another_size}", *IMPORT], 2,
     "data/demo_0/cameras/side/intrinsics: principal point (320, 240) at frame 0 is outside the 16x12"),
    ("import-extrinsic-not-orthonormal", ["import", "{not_rigid}", *IMPORT], 2, "data/demo_0/cameras/side/extrinsics: frame 0 is not a rigid"),
    ("import-extrinsic-last-row", ["import", "{last_row}", *IMPORT], 2, "last row [0.0, 0.0, 1.0, 1.0]"),
    ("import-state-length", ["import", "{short_state}", *IMPORT], 2, "data/demo_0/obs/state: 2 rows, but the episode has 3 frames"),
    ("import-action-length", ["import", "{long_actions}", *IMPORT], 2, "data/demo_1/actions: 6 rows, but the episode has 3 frames"),
    ("import-action-size-differs", ["import", "{action_size}", *IMPORT], 2, "data/demo_1/actions: size 7 differs from demo_0's 4"),
    ("import-crop-keeps-nothing", ["import", "{ok}", *IMPORT, "--crop-min", "5,5,5", "--crop-max", "6,6,6"], 2,
     "data/demo_0 frame 0: the crop box min=(5.0, 5.0, 5.0), max=(6.0, 6.0, 6.0) (world frame, metres) keeps none"),
    ("import-empty-crop-box", ["import", "{ok}", *IMPORT, "--crop-min", "1,1,1", "--crop-max", "0,0,0"], 2, "--crop-min"),
    ("import-integer-depth-without-scale", ["import", "{integer_depth}", *IMPORT], 2, "cameras/side/depth: is uint16: give --depth-scale"),
    ("import-no-camera-convention", ["import", "{ok}", "--task", "cube", "--out", "{tmp}/imp"], 2, "--camera-convention is required for RGB-D"),
    ("import-unknown-convention", ["import", "{ok}", *IMPORT, "--camera-convention", "ros"], 2, "--camera-convention: invalid choice"),
    ("import-unknown-camera", ["import", "{ok}", *IMPORT, "--cameras", "side,wrist"], 2, "--cameras names wrist, not a camera of demo_0; its cameras: side, top"),
    ("import-two-instructions", ["import", "{instructions}", *IMPORT], 2, "data/demo_1: instruction 'open the drawer' differs"),
    ("import-bad-task-name", ["import", "{ok}", *IMPORT, "--task", "../up"], 2, "--task must be a store name"),
    ("import-zero-points", ["import", "{ok}", *IMPORT, "--num-points", "0"], 2, "--num-points must be >= 1"),
    ("import-negative-depth-scale", ["import", "{ok}", *IMPORT, "--depth-scale", "-1"], 2, "--depth-scale must be a positive number"),
    ("import-missing-file", ["import", "{tmp}/none.hdf5", *IMPORT], 2, "none.hdf5 does not exist"),
    ("import-not-hdf5", ["import", "{text}", *IMPORT], 2, "text.ckpt: not an HDF5 file"),
    ("import-out-is-a-file", ["import", "{ok}", *IMPORT, "--out", "{text}"], 2, "text.ckpt exists and is not a directory"),
    # fit: the single-task policy
    ("fit-unknown-pooling", [*FIT, "--model.init_args.pooling", "sum"], 2, "pooling: Expected a typing.Literal"),
    ("fit-unknown-trainable-set", [*FIT, "--model.init_args.encoder_trainable", "most"], 2, "encoder_trainable: Expected"),
    ("fit-unknown-lr-schedule", [*FIT, "--model.init_args.lr_schedule", "step"], 2, "lr_schedule: Expected"),
    ("fit-execute-steps-past-horizon", [*FIT, "--model.init_args.execute_steps", "3"], 2, "execute_steps must be in [1, horizon=1]"),
    ("fit-missing-encoder-file", [*FIT, "--model.init_args.encoder_path", "{tmp}/none.pt"], 2, "none.pt does not exist"),
    ("fit-text-encoder-file", [*FIT, "--model.init_args.encoder_path", "{text}"], 2, "text.ckpt"),
    ("fit-empty-encoder-file", [*FIT, "--model.init_args.encoder_path", "{empty}"], 2, "empty.ckpt"),
    ("fit-random-encoder-file", [*FIT, "--model.init_args.encoder_path", "{random}"], 2, "random.ckpt"),
    ("fit-truncated-encoder-file", [*FIT, "--model.init_args.encoder_path", "{truncated}"], 2, "truncated.ckpt"),
    ("fit-missing-data-dir", [*FIT, "--data.init_args.data_dir", "{tmp}/nodata"], 2, "nodata/reach.zarr is not a zarr store"),
    ("fit-task-not-in-data", [*FIT, "--data.init_args.tasks", "shelf-place"], 2, "shelf-place"),
    ("fit-val-fraction-above-one", [*FIT, "--data.init_args.val_episodes", "1.5"], 2, "val_episodes"),
    ("fit-negative-augmentation", [*FIT, "--data.init_args.augment_shift", "-0.1"], 2, "augment_shift"),
    ("fit-random-ckpt-path", [*FIT, "--ckpt_path", "{random}"], 2, "random.ckpt"),
    ("fit-unknown-option", [*FIT, "--model.init_args.no_such_option", "1"], 2, "no_such_option"),
    ("fit-unknown-model-class", [*FIT, "--model", "lift3dvla.training.NoSuchPolicy"], 2, "NoSuchPolicy"),
    # fit: GC-MAE pretraining
    ("gcmae-mask-ratio-above-one", [*GCMAE, "--model.init_args.mask_ratio", "1.5"], 2, "mask_ratio"),
    ("gcmae-frame-gap-past-episodes", [*GCMAE, "--data.init_args.frame_gap", "100000"], 2, "frame_gap"),
    ("gcmae-zero-reference-steps", [*GCMAE, "--model.init_args.reference_steps", "0"], 2, "reference_steps must be >= 1, got 0"),
    # eval
    ("eval-missing-ckpt", [*EVAL, "--ckpt", "{tmp}/none.ckpt"], 2, "none.ckpt"),
    ("eval-text-ckpt", [*EVAL, "--ckpt", "{text}"], 2, "text.ckpt"),
    ("eval-empty-ckpt", [*EVAL, "--ckpt", "{empty}"], 2, "empty.ckpt"),
    ("eval-random-ckpt", [*EVAL, "--ckpt", "{random}"], 2, "random.ckpt"),
    ("eval-truncated-ckpt", [*EVAL, "--ckpt", "{truncated}"], 2, "truncated.ckpt"),
    ("eval-encoder-export-as-ckpt", [*EVAL, "--ckpt", "{encoder}"], 2, "encoder.pt"),
    ("eval-zero-episodes", [*EVAL, "--ckpt", "{policy}", "--episodes", "0"], 2, "--episodes"),
    ("eval-bad-seeds", [*EVAL, "--ckpt", "{policy}", "--seeds", "a,b"], 2, "--seeds takes comma-separated integers"),
    ("eval-negative-workers", [*EVAL, "--ckpt", "{policy}", "--workers", "-1"], 2, "--workers"),
    ("eval-unknown-task", [*EVAL, "--ckpt", "{policy}", "--tasks", "nosuch"], 2, "nosuch"),
    ("eval-untrained-task", [*EVAL, "--ckpt", "{policy}", "--tasks", "button-press"], 2, "not among the policy's training tasks"),
    ("eval-out-under-a-file", [*EVAL, "--ckpt", "{policy}", "--out", "{text}/eval.json"], 2, "--out: folder"),
    ("eval-video-dir-under-a-file", [*EVAL, "--ckpt", "{policy}", "--video-dir", "{text}/gifs"], 2, "--video-dir: folder"),
    # probe
    ("probe-missing-encoder", ["probe", "--encoder", "{tmp}/none.pt", "--data-dir", "{store}", "--tasks", "reach"], 2, "none.pt"),
    ("probe-text-encoder", ["probe", "--encoder", "{text}", "--data-dir", "{store}", "--tasks", "reach"], 2, "text.ckpt"),
    ("probe-task-not-in-data", [*PROBE, "--tasks", "shelf-place"], 2, "shelf-place"),
    ("probe-unknown-target", [*PROBE, "--targets", "hand,elbow"], 2, "elbow"),
    ("probe-missing-data-dir", ["probe", "--encoder", "fresh", "--data-dir", "{tmp}/nodata", "--tasks", "reach"], 2, "nodata"),
    ("probe-val-fraction-zero", [*PROBE, "--val-episodes", "0"], 2, "--val-episodes"),
    ("probe-zero-stride", [*PROBE, "--stride", "0"], 2, "--stride"),
    # sweep
    ("sweep-missing-file", ["sweep", "{tmp}/none.yaml", "--dry-run"], 2, "none.yaml"),
    ("sweep-bad-set-syntax", [*SWEEP, "--set", "pretrain.trainer.max_steps"], 2, "--set"),
    ("sweep-set-unknown-stage", [*SWEEP, "--set", "nostage.trainer.max_steps=1"], 2, "nostage"),
    ("sweep-unknown-preset", [*SWEEP, "--preset", "gpu"], 2, "gpu"),
    ("sweep-unknown-point", [*SWEEP, "--points", "0.99"], 2, "0.99"),
    ("sweep-zero-workers", [*SWEEP, "--workers", "0"], 2, "--workers"),
    ("sweep-unknown-level", [*SWEEP, "--level", "screen"], 2, "--level: invalid choice: 'screen' (choose from 'screening', 'confirmation')"),
    ("sweep-two-levels-without-level", ["sweep", "sweeps/mask_ratio.yaml", "--storage", "sqlite:///{tmp}/optuna.db"], 2,
     "give --level screening"),
    ("sweep-level-of-a-one-level-file", ["sweep", "sweeps/layers_stride.yaml", "--dry-run", "--level", "screening"], 2,
     "has no screening or confirmation section"),
    ("sweep-confirmation-before-screening", ["sweep", "sweeps/mask_ratio.yaml", "--level", "confirmation", "--storage",
                                             "sqlite:///{emptydb}"], 2, "screening study 'mask_ratio-cpu-screen'"),
    ("sweep-screening-by-rollouts", ["sweep", "{rollout_screen}", "--dry-run"], 2, "screening.objective.metric must be a feature probe's R^2"),
    ("sweep-unknown-storage-scheme", ["sweep", "sweeps/mask_ratio.yaml", "--dry-run", "--storage", "mongodb://x/y"], 2, "mongodb"),
    # sweep-report
    ("report-missing-database", ["sweep-report", "s", "--storage", "sqlite:///{tmp}/nowhere/optuna.db"], 2, "no such database file"),
    ("report-unreachable-postgres", ["sweep-report", "s", "--storage", "postgresql://u:secretpw@127.0.0.1:1/db"], 2, "cannot reach the storage"),
    ("report-unknown-study", ["sweep-report", "nosuch-study", "--storage", "sqlite:///{emptydb}"], 2, "nosuch-study"),
]


@pytest.fixture(scope="module")
def files(small_store_dir, reach_policy, tmp_path_factory):
    """The files the catalogue's rows name: a store, a policy checkpoint trained on reach, an encoder
    export, and damaged files (text, empty, random bytes, a truncated checkpoint)."""
    import optuna

    from lift3dvla.models import LiftedPointEncoder

    out = tmp_path_factory.mktemp("bad-input")
    LiftedPointEncoder(depth=1, num_groups=8, group_size=8).save_export(out / "encoder.pt")
    (out / "text.ckpt").write_text("not a checkpoint\n")
    (out / "empty.ckpt").write_bytes(b"")
    (out / "random.ckpt").write_bytes(np.random.default_rng(0).bytes(4096))
    (out / "truncated.ckpt").write_bytes(reach_policy.read_bytes()[:3000])
    optuna.create_study(storage=f"sqlite:///{out / 'empty.db'}", study_name="another")
    names = {"encoder": "encoder.pt", "text": "text.ckpt", "empty": "empty.ckpt", "random": "random.ckpt",
             "truncated": "truncated.ckpt", "emptydb": "empty.db"}
    screen = yaml.safe_load((Path(__file__).resolve().parents[1] / "sweeps/mask_ratio.yaml").read_text())
    screen["screening"]["objective"]["metric"] = "rollout/success_mean"
    (out / "rollout_screen.yaml").write_text(yaml.safe_dump(screen))
    names["rollout_screen"] = "rollout_screen.yaml"
    imports = bad_import_files(out)
    return {"store": str(small_store_dir), "policy": str(reach_policy), **{key: str(out / name) for key, name in names.items()}, **imports}


@pytest.mark.parametrize("argv,code,phrase", [row[1:] for row in CATALOGUE], ids=[row[0] for row in CATALOGUE])
def test_bad_input_gets_one_line_naming_it(argv, code, phrase, files, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("LIFT3DVLA_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])  # LightningCLI warns when given args beside pytest's argv
    argv = [arg.format(tmp=tmp_path, **files) for arg in argv]
    got = main(argv)
    captured = capsys.readouterr()
    err = [line for line in captured.err.strip().splitlines() if line.strip()]
    assert got == code, err[-3:]
    assert err and phrase in err[-1], err[-3:]
    assert "Traceback" not in captured.err, err[-5:]
    assert len(err) <= 2, err  # one line (and at most one warning before it)
    assert "secretpw" not in captured.err + captured.out
    if argv[0] == "import":
        assert not (tmp_path / "imp").exists()  # refused before anything is written


def test_the_catalogue_covers_every_command_forty_times():
    commands = [row[1][0] for row in CATALOGUE]
    assert len(CATALOGUE) >= 40 and len({row[0] for row in CATALOGUE}) == len(CATALOGUE)
    assert {"collect", "import", "fit", "eval", "probe", "sweep", "sweep-report"} <= set(commands)
