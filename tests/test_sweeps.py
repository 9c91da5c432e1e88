"""Optuna sweeps: sweep files, the runner on real SQLite and PostgreSQL storages, resume after a kill,
failed and pruned trials, two workers on one grid, the report and the ablations notebook."""

from __future__ import annotations

import contextlib
import getpass
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from lift3dvla.cli.sweep import main as sweep_main
from lift3dvla.cli.sweep import report_main
from lift3dvla.sweeps.report import machines_statement
from lift3dvla.sweeps.runner import this_machine
from lift3dvla.sweeps.storage import open_storage, open_study
from lift3dvla.training.precision import cpu_bf16_support
from lift3dvla.sweeps.spec import load_sweep, sweep_levels

ROOT = Path(__file__).resolve().parents[1]
SWEEP_FILES = sorted((ROOT / "sweeps").glob("*.yaml"))

# Tiny stages on the small reach store (64-point clouds): a few GC-MAE steps, one policy epoch with a
# 5-step rollout, a 1-episode evaluation. Real subprocesses of the real CLI, only small.
TINY_PRETRAIN = {
    "model": {"init_args": {"encoder": {"init_args": {"depth": 1, "num_groups": 16, "group_size": 8}}, "decoder_depth": 1,
                             "reference_steps": 10}},
    "data": {"init_args": {"num_points": 64, "tasks": "reach", "batch_size": 8, "num_workers": 0, "val_episodes": 0.34}},
    "trainer": {"max_steps": 2, "val_check_interval": 2, "check_val_every_n_epoch": None, "limit_val_batches": 1,
                "log_every_n_steps": 1, "enable_progress_bar": False, "enable_model_summary": False},
}
TINY_FINETUNE = {
    "model": {"init_args": {"hidden_dim": 16}},
    "data": {"init_args": {"num_points": 64, "tasks": "reach", "batch_size": 8, "num_workers": 0, "val_episodes": 0.0}},
    "trainer": {"max_epochs": 1, "limit_train_batches": 2, "check_val_every_n_epoch": 1, "log_every_n_steps": 1,
                "enable_progress_bar": False, "enable_model_summary": False, "callbacks": [
                    {"class_path": "lift3dvla.callbacks.RolloutEvaluation",
                     "init_args": {"every_n_epochs": 1, "episodes": 1, "workers": 0, "max_steps": 5, "video": False}},
                    {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                     "init_args": {"save_last": True, "save_top_k": 0, "save_on_train_epoch_end": True}}]},
}


def tiny_sweep(tmp: Path, store_dir: Path, name: str = "tiny", **fields) -> Path:
    """A sweep file over the tiny stages; ``fields`` replace its defaults (a pretrain-only mask-ratio grid)."""
    pretrain, finetune = tmp / "tiny_pretrain.yaml", tmp / "tiny_finetune.yaml"
    pretrain.write_text(yaml.safe_dump(TINY_PRETRAIN))
    finetune.write_text(yaml.safe_dump(TINY_FINETUNE))
    data = {"data.init_args.data_dir": str(store_dir)}
    spec = {
        "preset": "cpu",
        "presets": {"cpu": {"pretrain": [str(ROOT / "configs/gcmae/cpu.yaml"), str(pretrain)],
                            "finetune": [str(ROOT / "configs/policy/mlp-cpu.yaml"), str(finetune)],
                            "evaluate": {"episodes": 1, "workers": 0, "max_steps": 5}}},
        "stages": ["pretrain"],
        "overrides": {"pretrain": data, "finetune": data},
        "space": {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5, 0.75]}},
        "seeds": [0],
        "objective": {"metric": "val/loss", "direction": "minimize"},
        "sampler": "grid",
        "pruner": None,
        **fields,
    }
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def sweep_cli(*args: str, cwd: Path, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lift3dvla.cli", "sweep", *args], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kwargs)


def finish(process: subprocess.Popen, timeout: float = 600, code: int = 0) -> str:
    out, _ = process.communicate(timeout=timeout)
    assert process.returncode == code, out[-4000:]
    return out


def trials_of(study: str, url: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=study, storage=url).get_trials()


def cells(trials) -> list[str]:
    return [t.user_attrs["cell"] for t in trials]


@pytest.fixture
def stages_in_process(monkeypatch):
    """Each stage as ``lift3dvla.cli.main(args)`` in this process instead of a subprocess: the runner's
    commands, logs, exit codes and storage hand-over, without an interpreter start per stage (the real
    subprocesses, kills included: the ``slow`` tests)."""
    from lift3dvla.cli import main as cli_main
    from lift3dvla.sweeps import stages

    def run_stage(stage: str, args: list[str], log: Path, storage: str, threads: int | None = None) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        monkeypatch.setenv(stages.STORAGE_ENV, storage)  # as the subprocess's environment holds it
        with open(log, "w") as out, contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            print("$ lift3dvla " + " ".join(args), flush=True)
            try:
                code = cli_main(list(args))
            except Exception:  # what ends the subprocess: its traceback, then status 1
                traceback.print_exc(file=out)
                code = 1
        if code != 0:
            raise stages.StageFailed(stage, code, log)

    monkeypatch.setattr(stages, "run_stage", run_stage)


# --- sweep files -------------------------------------------------------------------------------


def _without_preflight(monkeypatch) -> None:
    """The pre-flight needs each preset's data and files (runs/...), which a fresh tree lacks; the tests
    of the pre-flight are below."""
    monkeypatch.setattr("lift3dvla.sweeps.preflight.preflight", lambda sweep, points: None)


@pytest.mark.parametrize("path", SWEEP_FILES, ids=lambda p: p.stem)
def test_every_sweep_file_dry_runs(path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    spec = yaml.safe_load(path.read_text())
    missing = [f for stage in ("pretrain", "finetune") for f in [spec["presets"]["cpu"].get(stage)] if f and not (ROOT / f).exists()]
    if missing:
        pytest.skip(f"{path.name} needs {', '.join(missing)}, not in this tree yet")
    _without_preflight(monkeypatch)
    assert sweep_main([str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "lift3dvla fit -c" in out
    for level in sweep_levels(path) or [None]:  # a two-level file: both levels' trials
        sweep = load_sweep(path, level=level)
        assert f"study '{sweep.study}'" in out
        if sweep.sampler["name"] == "grid" and level != "confirmation":
            assert f"{len(sweep.grid_points()) * len(sweep.seeds)} trials" in out


def test_two_level_files_screen_every_pretrained_point_and_confirm_by_rollouts():
    for path in SWEEP_FILES:
        if not sweep_levels(path):
            continue
        screen, confirm = (load_sweep(path, level=level) for level in ("screening", "confirmation"))
        assert screen.study.endswith("-screen") and confirm.study.endswith("-confirm")
        assert confirm.screening_study == screen.study and screen.metric.startswith("probe/")
        assert {p.stages for p in screen.grid_points()} == {("pretrain",)}  # no rollouts at the screening
        assert all("evaluate" in p.stages for p in confirm.grid_points()) and confirm.metric == "rollout/success_mean"
        assert screen.seeds == confirm.seeds and len(screen.seeds) == 3 and confirm.evaluate["episodes"] == 50
        assert screen.definition() != confirm.definition()


def test_sweep_files_define_the_papers_grids():
    grids = {p.stem: load_sweep(p, level="confirmation" if sweep_levels(p) else None) for p in SWEEP_FILES}
    assert [p.label for p in grids["mask_ratio"].grid_points()] == ["0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9"]
    assert grids["decoder_depth"].paper == {"1": 84.3, "2": 86.1, "4": 86.6, "16": 87.2}
    assert len(grids["layers_stride"].grid_points()) == 7 and grids["layers_stride"].paper["4x4"] == 87.7
    components = {p.label: p for p in grids["components"].grid_points()}
    assert components["rgb_baseline"].stages == ("finetune", "evaluate")
    assert ("model.init_args.objective", "static") in components["2ml_static"].overrides["pretrain"]
    assert grids["tune"].sampler["name"] == "tpe"
    screen = load_sweep(ROOT / "sweeps/mask_ratio.yaml", level="screening")  # pretrain only, scored by the probe's R^2
    assert screen.stages == ("pretrain",) and screen.metric == "probe/mean/object" and screen.direction == "maximize"
    assert [p.label for p in screen.grid_points()] == [p.label for p in grids["mask_ratio"].grid_points()]
    # The components' RGB baseline and 2ML have no pretraining to probe: screened are the three GC-MAE objectives.
    screened = load_sweep(ROOT / "sweeps/components.yaml", level="screening").grid_points()
    assert [p.label for p in screened] == ["2ml_static", "2ml_dynamic", "full_gcmae"]


# --- bad input, before any trial ---------------------------------------------------------------


def _fails(capsys, argv, *needles):
    assert sweep_main(argv) == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err, err
    return err


def test_bad_sweep_files_fail_before_any_trial(small_store_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "no-data-needed"  # each refusal comes before the pre-flight reads the data
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "a", sampel="grid"))], "unknown key(s) sampel", "allowed:")
    bad_key = {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_rati", "values": [0.5]}}
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "b", space=bad_key))], "point '0.5'", "mask_rati", "--print_config")
    bad_value = {"objective": {"stage": "pretrain", "key": "model.init_args.objective", "values": ["full", "both"]}}
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "c", space=bad_value))], "point 'both'", "full")
    empty = {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": []}}
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "d", space=empty))], "space.mask_ratio.values is empty")
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "e", space={}))], "space is empty")
    unreachable = "postgresql://sweeper:secret@127.0.0.1:1/optuna"
    err = _fails(capsys, [str(tiny_sweep(tmp_path, small_store_dir, "f")), "--storage", unreachable], "cannot reach the storage")
    assert "secret" not in err
    assert not (tmp_path / "runs").exists()  # nothing ran, nothing was written


def test_a_study_name_clash_with_another_search_space_is_refused(small_store_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    open_study(load_sweep(tiny_sweep(tmp_path, small_store_dir, "first", study="clash")), open_storage(url))
    other = {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5, 0.6]}}
    _fails(capsys, [str(tiny_sweep(tmp_path, small_store_dir, "second", study="clash", space=other)), "--storage", url],
           "study 'clash'", "different sweep definition", "space", "delete-study")
    assert trials_of("clash", url) == []


def test_set_points_and_seeds_pick_a_smaller_run(capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(ROOT)
    _without_preflight(monkeypatch)
    argv = ["sweeps/mask_ratio.yaml", "--dry-run", "--level", "confirmation", "--points", "0.2,0.9", "--seeds", "1",
            "--set", "pretrain.trainer.max_steps=7", "--set", "evaluate.episodes=3",
            "--storage", f"sqlite:///{tmp_path / 'none.db'}"]  # not this checkout's runs/: no screening to read
    assert sweep_main(argv) == 0
    out = capsys.readouterr().out
    assert "2 trials (2 points x 1 seeds)" in out and "point 0.6" not in out and "screening's best" not in out
    assert "point 0.2 (paper: -; chosen as grid end, --points): trial 0 seed 1" in out and out.count("--trainer.max_steps=7") == 2
    assert out.count("--episodes 3") == 2
    path, level = ROOT / "sweeps/mask_ratio.yaml", "confirmation"
    full, smaller = load_sweep(path, level=level), load_sweep(
        path, extra_overrides={"pretrain": {"trainer.max_steps": 7}}, only_points=["0.2"], level=level)
    assert smaller.definition() != full.definition()  # a smaller budget is another study
    assert load_sweep(path, only_points=["0.2"], only_seeds=[0], level=level).definition() == full.definition()
    _fails(capsys, argv[:4] + ["--set", "pretrain.trainer.max_steps"], "--set", "STAGE.KEY=VALUE", "pretrain, finetune, evaluate")
    _fails(capsys, argv[:4] + ["--set", "pretrain.trainer.max_stepz=7"], "max_stepz", "--print_config")
    _fails(capsys, argv[:4] + ["--points", "0.25"], "unknown point(s) 0.25", "0.2, 0.3")
    _fails(capsys, argv[:4] + ["--seeds", "5"], "--seeds", "[0, 1, 2]")
    _fails(capsys, argv[:4] + ["--seeds", "a"], "--seeds must be comma-separated integers")


# --- the pre-flight: each stage built before any trial ---------------------------------------------


def _refused(capsys, argv, field: str, *needles) -> str:
    """``argv`` ends with exit code 2 and one line naming ``field`` (``<stage>.<config key>``)."""
    assert sweep_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"lift3dvla sweep: {field}: ") and "\n" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


def test_preflight_refuses_a_setting_only_its_object_checks(small_store_dir, tmp_path, capsys, monkeypatch):
    # execute_steps=5 parses (an int) but the policy refuses it beside horizon=1 when it is built: the
    # trial would fail after its pretraining. The pre-flight builds finetune with a stand-in encoder.
    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, stages=["pretrain", "finetune"])
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    bad = ["--set", "finetune.model.init_args.execute_steps=5", "--storage", url]
    for dry in (["--dry-run"], []):
        _refused(capsys, [str(path), *bad, *dry], "finetune.model.init_args.execute_steps",
                 "execute_steps must be in [1, horizon=1], got 5", "point 0.5, seed 0")
    assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "runs").exists()  # no study, no trial, no log
    # A value of the first point is built too; one only a later point has is left to its trial (below).
    first = {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [1.0, 0.5]}}
    _refused(capsys, [str(tiny_sweep(tmp_path, small_store_dir, "first", space=first)), "--dry-run"],
             "pretrain.model.init_args.mask_ratio", "mask_ratio must be in (0, 1)", "point 1.0")
    # The model against the data (the policy's setup) and against a nested class's arguments.
    _refused(capsys, [str(path), "--dry-run", "--set", "finetune.model.init_args.horizon=2", "--set",
                      "finetune.model.init_args.execute_steps=2"], "finetune.model.init_args.horizon",
             "data horizon=1 is shorter than the policy horizon=2")
    _refused(capsys, [str(path), "--dry-run", "--set", "pretrain.model.init_args.encoder.init_args.num_groups=0"],
             "pretrain.model.init_args.encoder.init_args.num_groups", "must be >= 1")
    # What the runner reads after a stage: pretrain's encoder.pt, finetune's last.ckpt for evaluate.
    _refused(capsys, [str(path), "--dry-run", "--set", "pretrain.trainer.callbacks=[]"], "pretrain.trainer.callbacks",
             "EncoderExport")
    assert not (tmp_path / "runs").exists()


def test_preflight_refuses_missing_data(small_store_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, stages=["pretrain", "finetune"])
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    nowhere = tmp_path / "nowhere"
    for dry in (["--dry-run"], []):  # finetune's data: the trial would find it missing after its pretraining
        _refused(capsys, [str(path), "--storage", url, "--set", f"finetune.data.init_args.data_dir={nowhere}", *dry],
                 "finetune.data.init_args.data_dir", f"{nowhere}/reach.zarr is not a zarr store")
    _refused(capsys, [str(path), "--dry-run", "--set", "pretrain.data.init_args.tasks=drawer-open"],
             "pretrain.data.init_args.data_dir", "drawer-open.zarr is not a zarr store")  # a task the data lacks
    _refused(capsys, [str(path), "--dry-run", "--set", "pretrain.data.init_args.num_points=128"],
             "pretrain.data.init_args.num_points", "holds clouds of 64 points")
    assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "runs").exists()


def test_preflight_passes_a_good_sweep_and_writes_nothing(small_store_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, stages=["pretrain", "finetune", "evaluate"])
    assert sweep_main([str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "pre-flight: pretrain+finetune of point 0.5 built" in out and "2 trials" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml", "tiny_finetune.yaml", "tiny_pretrain.yaml"]


@pytest.mark.parametrize("path", SWEEP_FILES, ids=lambda p: p.stem)
def test_every_sweep_file_preflights_or_names_its_missing_input(path, capsys, monkeypatch):
    """With the preset's data and files in place the pre-flight passes; without them (a fresh tree) it
    names the field of the first missing one, a path that indeed does not exist."""
    monkeypatch.chdir(ROOT)
    code = sweep_main([str(path), "--dry-run"])
    err = capsys.readouterr().err.strip()
    if code == 0:
        return
    assert code == 2 and "\n" not in err, err
    fields = ("data.init_args.data_dir", "model.init_args.encoder_path", "pretrained_path")
    assert re.match(rf"lift3dvla sweep: (pretrain|finetune)\.\S*({'|'.join(map(re.escape, fields))}): ", err), err
    missing = re.search(r"(\S+\.(?:zarr|pt|bin))\b", err).group(1)
    assert not (ROOT / missing).exists(), err


# --- the runner ----------------------------------------------------------------------------------


def e2e_sweep(tmp: Path, store_dir: Path) -> Path:
    """A two-point grid through pretrain -> finetune -> evaluate."""
    return tiny_sweep(tmp, store_dir, "e2e", stages=["pretrain", "finetune", "evaluate"],
                      objective={"metric": "rollout/success_mean", "direction": "maximize"},
                      pruner={"class": "NopPruner"}, paper={0.5: 80.0, 0.75: 85.0}, plot="curve")


@pytest.fixture(scope="module")
def e2e(small_store_dir, tmp_path_factory):
    """The two-point grid in a real SQLite storage, both points at once in stage subprocesses."""
    tmp = tmp_path_factory.mktemp("e2e")
    out = finish(sweep_cli(str(e2e_sweep(tmp, small_store_dir)), "--workers", "2", cwd=tmp))
    return {"tmp": tmp, "out": out, "url": f"sqlite:///{tmp / 'runs/sweeps/optuna.db'}", "study": "e2e-cpu"}


def _check_e2e(e2e: dict, capsys) -> None:
    trials = trials_of(e2e["study"], e2e["url"])
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2, [t.user_attrs.get("error") for t in trials]
    assert sorted(t.params["mask_ratio"] for t in trials) == [0.5, 0.75]
    for t in trials:
        log_dir = Path(e2e["tmp"]) / t.user_attrs["log_dir"]
        assert (log_dir / "pretrain/checkpoints/encoder.pt").is_file() and (log_dir / "eval.json").is_file()
        assert list((log_dir / "finetune").glob("events.out.tfevents.*"))  # TensorBoard
        assert set(t.user_attrs["config"]) == {"pretrain", "finetune", "evaluate"}
        assert 0.0 <= t.value <= 1.0 and t.value == t.user_attrs["metrics"]["evaluate"]["rollout/success_mean"]
        assert t.intermediate_values  # the pruning callback reported the rollouts from inside the fit
        assert t.user_attrs["episodes"] == 1 and t.user_attrs["successes"] == round(t.value)  # eval.json's one rollout
    out_csv = Path(e2e["tmp"]) / "results.csv"
    assert report_main([e2e["study"], "--storage", e2e["url"], "--out", str(out_csv)]) == 0
    printed = capsys.readouterr().out
    assert "0.5 " in printed and "0.75" in printed and "85.0" in printed and "pooled rollouts (Wilson intervals):" in printed
    rows = out_csv.read_text().splitlines()
    assert rows[0].startswith("sweep,point,params,n_seeds,mean,std,ci_low,ci_high,paper") and len(rows) == 3


def test_a_grid_runs_its_stages_and_reports_both_points(small_store_dir, tmp_path, capsys, monkeypatch, stages_in_process):
    monkeypatch.chdir(tmp_path)
    assert sweep_main([str(e2e_sweep(tmp_path, small_store_dir))]) == 0
    _check_e2e({"tmp": tmp_path, "url": f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}", "study": "e2e-cpu"}, capsys)


@pytest.mark.slow
def test_two_point_grid_runs_end_to_end_in_subprocesses_and_reports_both_points(e2e, capsys):
    _check_e2e(e2e, capsys)


@pytest.mark.slow  # the in-process stand-in: test_a_trial_failed_as_stale_says_so
def test_a_killed_sweep_resumes_without_rerunning_finished_points(small_store_dir, tmp_path):
    path = tiny_sweep(tmp_path, small_store_dir, "killed")
    url = f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}"
    first = sweep_cli(str(path), "--heartbeat", "1", cwd=tmp_path, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        time.sleep(0.5)
        try:
            states = [t.state for t in trials_of("killed-cpu", url)]
        except Exception:  # no database or study yet
            continue
        if states == [TrialState.COMPLETE, TrialState.RUNNING]:
            break
    else:
        pytest.fail(f"the sweep never reached its second trial: {first.communicate()[0][-3000:]}")
    os.killpg(first.pid, signal.SIGKILL)  # the sweep and its stage subprocess, mid-trial
    first.wait()
    done_before = trials_of("killed-cpu", url)[0]

    out = finish(sweep_cli(str(path), "--heartbeat", "1", cwd=tmp_path))
    trials = trials_of("killed-cpu", url)
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.COMPLETE], out
    assert trials[0].datetime_complete == done_before.datetime_complete  # not rerun
    assert trials[1].user_attrs["cell"] == trials[2].user_attrs["cell"] != trials[0].user_attrs["cell"]
    # Everything done: a third run has nothing to do.
    assert "nothing to do" in finish(sweep_cli(str(path), cwd=tmp_path))


def test_points_run_now_and_a_later_run_fills_in_the_rest(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, "picked")
    url = f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}"
    budget = ["--set", "pretrain.data.init_args.batch_size=4", "--study", "picked-batch4"]
    assert sweep_main([str(path), *budget, "--points", "0.75"]) == 0
    (only,) = trials_of("picked-batch4", url)
    assert only.params["mask_ratio"] == 0.75 and only.state == TrialState.COMPLETE
    assert "--data.init_args.batch_size=4" in only.user_attrs["config"]["pretrain"]
    assert sweep_main([str(path), *budget]) == 0
    trials = trials_of("picked-batch4", url)
    assert [t.params["mask_ratio"] for t in trials] == [0.75, 0.5] and trials[0].datetime_complete == only.datetime_complete


def test_reuse_key_is_what_a_trial_computes(small_store_dir, tmp_path):
    from lift3dvla.sweeps.runner import reuse_key

    masks = load_sweep(tiny_sweep(tmp_path, small_store_dir, "masks", space={
        "mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5, 0.6]}}))
    depths = load_sweep(tiny_sweep(tmp_path, small_store_dir, "depths", space={
        "decoder_depth": {"stage": "pretrain", "key": "model.init_args.decoder_depth", "values": [1, 4]}}))
    (half, _), (preset_mask, _) = masks.cells()  # configs/gcmae/cpu.yaml's ratio is 0.6; the tiny file's depth 1
    (preset_depth, _), (deeper, _) = depths.cells()
    assert reuse_key(masks, preset_mask, 0) == reuse_key(depths, preset_depth, 0)  # the same fit
    assert len({reuse_key(masks, half, 0), reuse_key(masks, preset_mask, 0), reuse_key(depths, deeper, 0)}) == 3
    assert reuse_key(masks, preset_mask, 0) != reuse_key(masks, preset_mask, 1)  # another seed
    key = reuse_key(masks, preset_mask, 0)
    (tmp_path / "tiny_pretrain.yaml").write_text(yaml.safe_dump({**TINY_PRETRAIN, "trainer": {**TINY_PRETRAIN["trainer"], "max_steps": 3}}))
    assert reuse_key(masks, preset_mask, 0) != key  # a config file's content changed


def test_a_point_another_study_computed_is_recorded_from_it(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}"
    masks = tiny_sweep(tmp_path, small_store_dir, "masks", space={
        "mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5, 0.6]}})
    depths = tiny_sweep(tmp_path, small_store_dir, "depths", space={
        "decoder_depth": {"stage": "pretrain", "key": "model.init_args.decoder_depth", "values": [1, 4]}})
    assert sweep_main([str(masks)]) == 0
    assert sweep_main([str(depths)]) == 0
    _, preset_mask = trials_of("masks-cpu", url)
    preset_depth, deeper = trials_of("depths-cpu", url)
    assert preset_depth.user_attrs["reused_from"] == f"masks-cpu trial {preset_mask.number}"
    assert preset_depth.value == preset_mask.value and preset_depth.user_attrs["log_dir"] == preset_mask.user_attrs["log_dir"]
    assert not (tmp_path / f"runs/sweeps/depths-cpu/trial_{preset_depth.number}/pretrain").exists()  # nothing ran
    assert "reused_from" not in deeper.user_attrs and (tmp_path / f"runs/sweeps/depths-cpu/trial_{deeper.number}/pretrain").is_dir()
    assert deeper.user_attrs["machine"] == this_machine() and this_machine()["cpu_bf16"] == cpu_bf16_support().native
    assert preset_depth.user_attrs["machine"] == preset_mask.user_attrs["machine"]  # where its numbers were computed


def test_a_point_reused_from_a_trial_without_a_machine_says_not_recorded(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}"
    masks = tiny_sweep(tmp_path, small_store_dir, "older", space={
        "mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.6]}})
    with monkeypatch.context() as before:  # a sweep from before trials recorded their machine
        before.setattr("lift3dvla.sweeps.runner.this_machine", lambda: None)
        assert sweep_main([str(masks)]) == 0
    depths = tiny_sweep(tmp_path, small_store_dir, "newer", space={
        "decoder_depth": {"stage": "pretrain", "key": "model.init_args.decoder_depth", "values": [1]}})  # the tiny preset's
    assert sweep_main([str(depths)]) == 0
    (reused,) = trials_of("newer-cpu", url)
    assert "reused_from" in reused.user_attrs and reused.user_attrs["machine"] is None
    assert "1 not recorded" in machines_statement(optuna.load_study(study_name="newer-cpu", storage=url))


def test_a_failing_trial_is_recorded_and_the_next_one_runs(small_store_dir, tmp_path, capsys, monkeypatch, stages_in_process):
    # mask_ratio 1.0 parses (a float) but GC-MAE refuses it when the trial builds the model; the
    # pre-flight builds only the first point (0.5), so the second point's trial is the one that fails.
    monkeypatch.chdir(tmp_path)
    space = {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5, 1.0, 0.75]}}
    assert sweep_main([str(tiny_sweep(tmp_path, small_store_dir, "failing", space=space))]) == 1
    out = capsys.readouterr().out
    done, failed, after = trials_of("failing-cpu", f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}")
    assert failed.state == TrialState.FAIL and "mask_ratio must be in (0, 1)" in failed.user_attrs["error"]
    assert "pretrain exited with status 2" in failed.user_attrs["error"]  # 2: a setting refused (lift3dvla fit)
    assert done.state == after.state == TrialState.COMPLETE and after.params["mask_ratio"] == 0.75  # the sweep went on
    assert "this run: 2 completed, 0 pruned, 1 failed" in out
    (line,) = [line for line in out.splitlines() if line.startswith(f"  trial {failed.number} failed: ")]
    assert "pretrain exited with status 2" in line and "mask_ratio must be in (0, 1)" in line, out[-3000:]


def test_a_sweep_whose_trials_all_fail_exits_1_and_names_them(small_store_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)

    def fail(sweep, point, seed, *, trial, **_):
        raise RuntimeError(f"trial {trial} broke at mask_ratio {point.params['mask_ratio']}\nsecond line of the error")

    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", fail)
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert sweep_main([str(tiny_sweep(tmp_path, small_store_dir, "broken")), "--storage", url]) == 1
    out = capsys.readouterr().out
    summary = out[out.index("this run: "):].splitlines()
    assert summary == ["this run: 0 completed, 0 pruned, 2 failed", "  trial 0 failed: trial 0 broke at mask_ratio 0.5",
                       "  trial 1 failed: trial 1 broke at mask_ratio 0.75"], out
    trials = trials_of("broken-cpu", url)
    assert [t.state for t in trials] == [TrialState.FAIL] * 2
    assert trials[1].user_attrs["error"] == "trial 1 broke at mask_ratio 0.75\nsecond line of the error"
    # A rerun retries each failed cell once; when they pass, the exit code is 0 again.
    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", _passes)
    assert sweep_main([str(tiny_sweep(tmp_path, small_store_dir, "broken")), "--storage", url]) == 0
    assert "this run: 2 completed, 0 pruned, 0 failed" in capsys.readouterr().out


def test_a_trial_whose_objective_is_not_a_number_fails_saying_so(small_store_dir, tmp_path, capsys, monkeypatch):
    """Optuna refuses a NaN value; the trial must then fail at once, not stay RUNNING until it goes stale."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages",
                        lambda sweep, point, seed, *, metrics, **_: metrics.update(pretrain={"val/loss": float("nan")}))
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert sweep_main([str(tiny_sweep(tmp_path, small_store_dir, "nan")), "--storage", url]) == 1
    trials = trials_of("nan-cpu", url)
    assert [t.state for t in trials] == [TrialState.FAIL] * 2
    assert trials[0].user_attrs["error"].startswith("the objective 'val/loss' is nan")
    assert "this run: 0 completed, 0 pruned, 2 failed" in capsys.readouterr().out


def _passes(sweep, point, seed, *, metrics, **_):
    metrics["pretrain"] = {"val/loss": point.params["mask_ratio"]}


def test_workers_share_the_cores_among_their_stage_processes(monkeypatch):
    from lift3dvla.sweeps.runner import stage_threads
    from lift3dvla.sweeps.stages import STORAGE_ENV, stage_env

    assert stage_threads(1, cores=2) is None  # one worker: torch's default, every core
    assert [stage_threads(w, cores=c) for w, c in [(2, 2), (4, 2), (3, 16), (2, 16)]] == [1, 1, 5, 8]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert "OMP_NUM_THREADS" not in stage_env("sqlite:///s.db")
    env = stage_env("sqlite:///s.db", threads=1)
    assert env["OMP_NUM_THREADS"] == "1" and env[STORAGE_ENV] == "sqlite:///s.db"
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's setting wins
    assert stage_env("sqlite:///s.db", threads=1)["OMP_NUM_THREADS"] == "3"


@pytest.mark.parametrize("workers", [1, 2])
def test_each_trial_gets_its_workers_share_of_the_cores(workers, small_store_dir, tmp_path, monkeypatch):
    from lift3dvla.sweeps.runner import stage_threads

    monkeypatch.chdir(tmp_path)
    seen = []

    def record(sweep, point, seed, *, metrics, threads, **_):
        seen.append(threads)
        _passes(sweep, point, seed, metrics=metrics)

    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", record)
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert sweep_main([str(tiny_sweep(tmp_path, small_store_dir, "shared")), "--storage", url, "--workers", str(workers)]) == 0
    assert seen == [stage_threads(workers)] * 2 and (seen[0] is None) == (workers == 1)


def test_a_trial_failed_as_stale_says_so(small_store_dir, tmp_path, capsys, monkeypatch):
    """A trial left RUNNING by a killed sweep (its heartbeat stopped) is failed by the next run with an
    ``error`` attribute; its cell runs again, and the earlier run's failure does not fail this run."""
    from lift3dvla.sweeps.runner import cell_key

    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, "stale")
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    storage = open_storage(url, heartbeat=1)
    killed = open_study(load_sweep(path), storage).ask()
    storage.record_heartbeat(killed._trial_id)
    for key, value in {"cell": cell_key({"mask_ratio": 0.5, "seed": 0}), "point": "0.5", "run": "killed"}.items():
        killed.set_user_attr(key, value)
    time.sleep(3.5)  # three missed beats of 1 s
    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", _passes)
    assert sweep_main([str(path), "--storage", url, "--heartbeat", "1"]) == 0
    out = capsys.readouterr().out
    stale, *rest = trials_of("stale-cpu", url)
    assert stale.state == TrialState.FAIL and stale.user_attrs["error"].startswith("stale: no heartbeat for 3 s"), stale.user_attrs
    assert [t.state for t in rest] == [TrialState.COMPLETE] * 2 and rest[0].user_attrs["cell"] == stale.user_attrs["cell"]
    assert "trial 0 was left running by a sweep that stopped" in out and "this run: 2 completed, 0 pruned, 0 failed" in out


def test_a_cut_off_trials_fit_goes_on_from_its_last_checkpoint(small_store_dir, tmp_path, capsys, monkeypatch, stages_in_process):
    """The cell of a trial a killed sweep left with a fit's last.ckpt (here: a fit stopped at step 1 of 2)
    runs again from that checkpoint, in a copy: the failed trial keeps its files, the new one gets the
    earlier part's TensorBoard events (the probe at step 0) and its recorded command is the one from the start."""
    import torch
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from lift3dvla.cli import main as cli_main
    from lift3dvla.sweeps.runner import cell_key, reuse_key
    from lift3dvla.sweeps.stages import CUT_OFF_CKPT, cut_off_checkpoint, fit_args, run_trial_stages

    monkeypatch.chdir(tmp_path)
    path = tiny_sweep(tmp_path, small_store_dir, "cut", space={
        "mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": [0.5]}})
    sweep = load_sweep(path)
    point = sweep.point({"mask_ratio": 0.5})
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    storage = open_storage(url, heartbeat=1)
    study = open_study(sweep, storage)
    study.enqueue_trial({"mask_ratio": 0.5, "seed": 0})  # as the runner claims a cell
    killed = study.ask()
    storage.record_heartbeat(killed._trial_id)
    killed_dir = tmp_path / "runs/sweeps/cut-cpu/trial_0"
    for key, value in {"cell": cell_key({"mask_ratio": 0.5, "seed": 0}), "point": "0.5", "run": "killed", "seed": 0,
                       "reuse_key": reuse_key(sweep, point, 0), "log_dir": str(killed_dir)}.items():
        killed.set_user_attr(key, value)
    partial = fit_args(sweep, point, "pretrain", seed=0, save_dir="runs/sweeps/cut-cpu", trial=0, trial_id=killed._trial_id, encoder=None)
    assert cli_main(partial + ["--trainer.max_steps=1", "--trainer.val_check_interval=1"]) == 0  # as if killed after step 1
    assert (killed_dir / "pretrain/checkpoints/last.ckpt").is_file()
    time.sleep(3.5)  # three missed beats of 1 s
    assert sweep_main([str(path), "--storage", url, "--heartbeat", "1"]) == 0
    stale, rerun = trials_of("cut-cpu", url)
    assert stale.state == TrialState.FAIL and rerun.state == TrialState.COMPLETE, rerun.user_attrs
    assert rerun.user_attrs["resumed_from"] == "trial 0" and "goes on from the checkpoints of trial 0" in capsys.readouterr().out
    log = (Path(rerun.user_attrs["log_dir"]) / "pretrain.log").read_text()
    assert "--ckpt_path" in log and "--ckpt_path" not in " ".join(rerun.user_attrs["config"]["pretrain"])

    def probes(path: Path) -> list[float]:  # the hand probe's R^2, in the order logged
        return [s.value for s in EventAccumulator(str(path)).Reload().Scalars("probe/mean/hand")]

    cut_off = probes(killed_dir / "pretrain")  # the untrained encoder's, then after its one step
    resumed = [probes(e) for e in (Path(rerun.user_attrs["log_dir"]) / "pretrain").glob("events.*")
               if not (killed_dir / "pretrain" / e.name).exists()]
    assert len(resumed) == 1 and len(cut_off) == 2 and cut_off[0] != cut_off[1]
    assert resumed[0][0] == cut_off[1]  # its first probe saw the cut-off fit's last weights: it did not start over
    metrics = rerun.user_attrs["metrics"]["pretrain"]
    assert metrics["probe/mean/hand@step0"] == pytest.approx(cut_off[0])  # the report's start: the untrained encoder
    assert (killed_dir / "pretrain/checkpoints/last.ckpt").is_file()  # copied, not moved
    # The resumed fit's last.ckpt is its own final one: beside a copied last.ckpt Lightning would have
    # written last-v1.ckpt and left the copy's step-1 weights where evaluation and a later resume read.
    checkpoints = Path(rerun.user_attrs["log_dir"]) / "pretrain/checkpoints"
    steps = {p.name: torch.load(p, weights_only=True, map_location="cpu")["global_step"] for p in checkpoints.glob("*.ckpt")
             if p.name.startswith("last") or p.name == CUT_OFF_CKPT}
    assert steps == {"last.ckpt": 2, CUT_OFF_CKPT: 1}, steps
    assert cut_off_checkpoint(checkpoints) == checkpoints / "last.ckpt"  # cut off again: it goes on from the newest
    # A fit the cut-off trial had finished (killed in a later stage) saves nothing when it goes on: its
    # checkpoint is put back as its last.ckpt, the one a finetune's evaluation reads.
    shutil.copytree(checkpoints.parent, tmp_path / "runs/sweeps/cut-cpu/trial_9/pretrain")
    run_trial_stages(sweep, point, 0, save_dir=Path("runs/sweeps/cut-cpu"), trial=9, trial_id=rerun._trial_id, storage=url,
                     metrics={}, commands={})
    finished = tmp_path / "runs/sweeps/cut-cpu/trial_9/pretrain/checkpoints"
    assert torch.load(finished / "last.ckpt", weights_only=True, map_location="cpu")["global_step"] == 2
    assert not (finished / CUT_OFF_CKPT).exists()
    (checkpoints / "last.ckpt").unlink()
    assert cut_off_checkpoint(checkpoints) == checkpoints / CUT_OFF_CKPT and cut_off_checkpoint(tmp_path) is None


def test_a_pruned_trial_is_recorded_as_pruned(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    # No rollout success reaches 2.0: ThresholdPruner prunes at the first report, inside the fit.
    space = {"lr": {"stage": "finetune", "key": "model.init_args.lr", "values": [1e-3]}}
    path = tiny_sweep(tmp_path, small_store_dir, "pruned", stages=["finetune"], space=space,
                      objective={"metric": "rollout/success_mean", "direction": "maximize"},
                      pruner={"class": "ThresholdPruner", "lower": 2.0})
    monkeypatch.chdir(tmp_path)
    assert sweep_main([str(path)]) == 0
    (trial,) = trials_of("pruned-cpu", f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}")
    assert trial.state == TrialState.PRUNED and trial.user_attrs["pruned_at_epoch"] == 0
    assert list(trial.intermediate_values) == [0]


def _two_workers_split_the_grid(store_dir: Path, tmp: Path, url: str) -> None:
    path = tiny_sweep(tmp, store_dir, "shared")  # two points, started at once: each worker takes one
    workers = [sweep_cli(str(path), "--storage", url, "--heartbeat", "2", cwd=tmp) for _ in range(2)]
    outs = [finish(w) for w in workers]
    trials = trials_of("shared-cpu", url)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2, outs
    assert sorted(cells(trials)) == sorted(set(cells(trials)))  # no grid point twice
    assert len({t.user_attrs["run"] for t in trials}) == 2, outs  # both workers took a share


def test_two_worker_threads_split_a_grid(small_store_dir, tmp_path, capsys, monkeypatch):
    """The claim lock in one process (``--workers 2``); worker processes on SQLite and PostgreSQL: slow."""
    monkeypatch.chdir(tmp_path)
    ran = []

    def slow_pass(sweep, point, seed, *, metrics, **_):
        ran.append(threading.current_thread().name)
        time.sleep(1.0)  # both workers are busy at once, so each must claim a different cell
        _passes(sweep, point, seed, metrics=metrics)

    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", slow_pass)
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    argv = [str(tiny_sweep(tmp_path, small_store_dir, "shared")), "--storage", url, "--workers", "2", "--heartbeat", "1"]
    assert sweep_main(argv) == 0
    trials = trials_of("shared-cpu", url)
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2 and sorted(cells(trials)) == sorted(set(cells(trials)))
    assert len(set(ran)) == 2, ran  # both threads took a share


@pytest.mark.slow
def test_two_worker_processes_split_a_grid_on_sqlite(small_store_dir, tmp_path):
    _two_workers_split_the_grid(small_store_dir, tmp_path, f"sqlite:///{tmp_path / 'shared.db'}")


# --- PostgreSQL, the multi-machine path ----------------------------------------------------------


def _postgres_bin() -> Path | None:
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).resolve().parent
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"))
    return versions[-1].parent if versions else None


@pytest.fixture(scope="module")
def postgres_url():
    """A throwaway PostgreSQL server on a free localhost port (as user postgres when we are root)."""
    bin_dir = _postgres_bin()
    if bin_dir is None:
        message = "PostgreSQL is not installed (make install adds Debian's postgresql); skipping the PostgreSQL sweep test"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    data = Path(tempfile.mkdtemp(prefix="lift3dvla-pg-"))
    if as_user:
        shutil.chown(data, "postgres")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    user = "postgres" if as_user else getpass.getuser()
    run = lambda *cmd: subprocess.run([*as_user, *cmd], capture_output=True, text=True, timeout=120)  # noqa: E731
    init = run(str(bin_dir / "initdb"), "-D", str(data / "db"), "-U", user, "--auth=trust")
    start = run(str(bin_dir / "pg_ctl"), "-D", str(data / "db"), "-l", str(data / "log"), "-w", "start", "-o",
                f"-p {port} -k {data} -c listen_addresses=127.0.0.1") if init.returncode == 0 else init
    if start.returncode != 0:
        shutil.rmtree(data, ignore_errors=True)
        pytest.fail(f"PostgreSQL did not start: {start.stdout}{start.stderr}")
    yield f"postgresql://{user}@127.0.0.1:{port}/postgres"
    run(str(bin_dir / "pg_ctl"), "-D", str(data / "db"), "-m", "immediate", "stop")
    shutil.rmtree(data, ignore_errors=True)


@pytest.mark.slow
def test_two_worker_processes_split_a_grid_on_postgresql(small_store_dir, tmp_path, postgres_url):
    _two_workers_split_the_grid(small_store_dir, tmp_path, postgres_url)


# --- the notebook --------------------------------------------------------------------------------


def _drawn_study(url: str, name: str, plot: str, labels: list[str], paper: dict, level: str = "") -> None:
    """A study as the runner leaves it (two seeds per point), for the figure kinds the tiny sweep has not;
    at a ``level`` one of a two-level sweep's pair (the confirmation's trials with 10 rollouts each)."""
    study = optuna.create_study(study_name=name, storage=url, direction="maximize")
    space = [{"name": "point", "choices": {label: {} for label in labels}}]
    metric = "probe/mean/object" if level == "screening" else "rollout/success_mean"
    for key, value in {"definition": {"metric": metric, "space": space, "level": level}, "paper": paper, "plot": plot,
                       "space": ["point"], "description": "drawn by the test", "level": level,
                       "chosen": {label: ["grid end"] for label in labels} if level == "confirmation" else {}}.items():
        study.set_user_attr(key, value)
    rollouts = lambda value: {"successes": round(10 * value), "episodes": 10,  # noqa: E731
                              "metrics": {"pretrain": {"probe/mean/object": 0.7 + value / 10}}} if level == "confirmation" else {}
    distributions = {"point": optuna.distributions.CategoricalDistribution(labels),
                     "seed": optuna.distributions.CategoricalDistribution([0, 1])}
    for seed in (0, 1):
        for i, label in enumerate(labels):
            study.add_trial(optuna.trial.create_trial(
                params={"point": label, "seed": seed}, distributions=distributions, value=0.1 * i + 0.05 * seed,
                user_attrs={"point": label, "seed": seed, "log_dir": "/nonexistent", **rollouts(0.1 * i + 0.05 * seed)}))


@pytest.mark.slow
def test_ablations_notebook_runs_headless_and_writes_figures(e2e, tmp_path):
    import nbformat
    from nbclient import NotebookClient

    db = tmp_path / "optuna.db"
    shutil.copy(Path(e2e["tmp"]) / "runs/sweeps/optuna.db", db)
    url = f"sqlite:///{db}"
    _drawn_study(url, "bars", "bars", ["rgb_baseline", "2ml", "full_gcmae"], {"rgb_baseline": 68.2, "full_gcmae": 88.6})
    _drawn_study(url, "table", "table", ["1x1", "2x1", "2x2", "4x4"], {"1x1": 82.5, "4x4": 87.7})
    _drawn_study(url, "pair-screen", "curve", ["0.2", "0.6", "0.9"], {"0.6": "best"}, level="screening")
    _drawn_study(url, "pair-confirm", "curve", ["0.2", "0.9"], {"0.6": "best"}, level="confirmation")
    notebook = nbformat.read(ROOT / "notebooks/ablations.ipynb", as_version=4)
    figures = tmp_path / "figures"
    env = {"LIFT3DVLA_SWEEP_STORAGE": url, "LIFT3DVLA_FIGURES_DIR": str(figures), "MPLBACKEND": "Agg"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(e2e["tmp"])}}).execute()
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    written = sorted(p.name for p in figures.glob("*.png"))
    assert {"e2e-cpu.png", "e2e-cpu_curves.png", "bars.png", "table.png", "pair-screen.png", "pair-confirm.png",
            "pair-levels.png", "screening-vs-rollouts.png"} <= set(written), written


# --- the report's intervals and ordering statements ------------------------------------------------


def _measured_study(values: dict[str, list[float]], paper: dict, direction: str = "maximize",
                    starts: list[float] | None = None) -> optuna.Study:
    """An in-memory study as the runner leaves it: one trial per (point, seed) with the given values
    (and, with ``starts``, seed i's objective at step 0 as the runner records it); a value None is a
    seed not run."""
    study = optuna.create_study(study_name="measured", direction=direction)
    study.set_user_attr("paper", paper)
    study.set_user_attr("definition", {"metric": "rollout/success_mean", "space": []})
    labels = list(values)
    distributions = {"point": optuna.distributions.CategoricalDistribution(labels),
                     "seed": optuna.distributions.CategoricalDistribution(list(range(10)))}
    for label, seeds in values.items():
        for seed, value in enumerate(seeds):
            if value is None:
                continue
            metrics = {"rollout/success_mean": value} | ({"rollout/success_mean@step0": starts[seed]} if starts else {})
            study.add_trial(optuna.trial.create_trial(params={"point": label, "seed": seed}, distributions=distributions, value=value,
                                                      user_attrs={"point": label, "seed": seed, "metrics": {"pretrain": metrics}}))
    return study


def test_scalars_keep_a_value_logged_at_step_0_beside_the_last(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from lift3dvla.sweeps.stages import scalars

    writer = SummaryWriter(str(tmp_path))
    for step, value in ((0, 0.5), (200, 0.7), (400, 0.8)):
        writer.add_scalar("probe/mean/object", value, step)
    writer.add_scalar("val/loss", 1.0, 0)  # logged once: its only value is its last
    writer.add_scalar("train/loss", 2.0, 9)
    writer.add_scalar("train/loss", 1.5, 19)
    writer.close()
    assert scalars(tmp_path) == pytest.approx({"probe/mean/object": 0.8, "probe/mean/object@step0": 0.5, "val/loss": 1.0, "train/loss": 1.5})


def test_the_report_gives_each_points_gain_over_its_start_paired_by_seed():
    from lift3dvla.sweeps.report import format_table, ordering_statements, summarize

    # Seed 0 starts highest: the values' spread over seeds is mostly the start's, the gains' much smaller.
    study = _measured_study({"0.2": [0.85, 0.82, 0.80], "0.6": [0.81, 0.79, 0.78]}, {"0.6": "best"}, starts=[0.80, 0.78, 0.75])
    rows = {r["point"]: r for r in summarize(study)}
    assert rows["0.2"]["start"] == pytest.approx(0.7767, abs=1e-4) and rows["0.2"]["gain"] == pytest.approx(0.0467, abs=1e-4)
    assert rows["0.2"]["gain_low"] > 0 > rows["0.6"]["gain_low"]  # 0.2 gains 0.05, 0.04, 0.05; 0.6 gains 0.01, 0.01, 0.03
    assert rows["0.2"]["ci_low"] < rows["0.6"]["mean"]  # over seeds alone 0.2's interval holds 0.6's mean
    text = "\n".join(ordering_statements(list(rows.values())))
    # ... but 0.2 is above 0.6 in every seed: paired by seed (0.04, 0.03, 0.02) the difference is resolved.
    assert ("is below our best 0.2 (0.823 [0.761, 0.886]) by more than the interval (0.2 - 0.6 paired over seeds 0, 1, 2: "
            "+0.030 [+0.005, +0.055]): the paper's ordering does not hold") in text, text
    assert "our best point against the start (the objective at step 0, before training): +0.047 [" in text, text
    assert "by more than the interval: 0.2\n" in text + "\n", text
    assert "gain_low" in format_table(list(rows.values()))
    # each seed's value beside its own gain over that seed's start
    assert "| 0.2 | 3 | s0 0.850 (+0.050), s1 0.820 (+0.040), s2 0.800 (+0.050) |" in format_table(list(rows.values()), markdown=True)
    assert rows["0.2"]["n_start"] == 3
    without = summarize(_measured_study({"0.2": [0.85]}, {}))
    assert without[0]["start"] == "" and without[0]["n_start"] == 0 and "gain" not in format_table(without)
    assert "start" not in "\n".join(ordering_statements(without))


def test_paired_difference_is_the_paired_t_interval_over_common_seeds():
    from scipy.stats import ttest_rel

    from lift3dvla.sweeps.report import paired_difference, summarize

    a, b = [0.71, 0.80, 0.66, 0.90], [0.70, 0.74, None, 0.81]  # b lacks seed 2: seeds 0, 1, 3 pair
    rows = {r["point"]: r for r in summarize(_measured_study({"a": a, "b": b}, {}))}
    difference = paired_difference(rows["a"], rows["b"])
    reference = ttest_rel([0.71, 0.80, 0.90], [0.70, 0.74, 0.81]).confidence_interval()  # scipy's paired t test
    assert difference["seeds"] == ["0", "1", "3"] and difference["mean"] == pytest.approx((0.01 + 0.06 + 0.09) / 3)
    assert (difference["low"], difference["high"]) == pytest.approx((reference.low, reference.high))
    assert paired_difference(rows["b"], rows["a"])["low"] == pytest.approx(-reference.high)
    one = {r["point"]: r for r in summarize(_measured_study({"a": [0.5, 0.6, None], "b": [None, 0.7, 0.8]}, {}))}
    assert paired_difference(one["a"], one["b"])["low"] is None  # one common seed: no interval


def test_points_with_intervals_but_one_common_seed_are_not_compared():
    from lift3dvla.sweeps.report import ordering_statements, summarize

    rows = summarize(_measured_study({"1x1": [0.50, 0.52, None], "4x4": [None, 0.80, 0.82]}, {"1x1": 82.5, "4x4": 87.7}))
    assert all(r["ci_low"] != "" for r in rows)  # each point alone has an interval
    text = "\n".join(ordering_statements(rows))
    assert "4x4 above 1x1 (paper: 87.7 vs 82.5): not resolved, without intervals to compare" in text, text
    assert "paired over seeds 1: +0.280)" in text, text


def test_each_point_gets_the_t_interval_of_its_seeds():
    from lift3dvla.sweeps.report import summarize

    rows = {r["point"]: r for r in summarize(_measured_study({"a": [1.0, 2.0, 3.0], "b": [5.0]}, {}))}
    half = 4.302652729911275 / 3 ** 0.5  # Student's t, 2 degrees of freedom, 97.5%; std 1 over sqrt(3)
    assert rows["a"]["ci_low"] == pytest.approx(2.0 - half) and rows["a"]["ci_high"] == pytest.approx(2.0 + half)
    assert rows["b"]["n_seeds"] == 1 and rows["b"]["ci_low"] == rows["b"]["ci_high"] == ""


@pytest.mark.parametrize("ours,expect", [
    ({"1x1": [0.50, 0.52, 0.51], "4x4": [0.80, 0.82, 0.81]}, ["our best point: 4x4", "4x4 (0.810 [", "is our best too",
                                                              "4x4 above 1x1 (paper: 87.7 vs 82.5): holds"]),
    ({"1x1": [0.80, 0.82, 0.81], "4x4": [0.50, 0.52, 0.51]}, ["our best point: 1x1", "is below our best 1x1",
                                                              "does not hold", "4x4 above 1x1 (paper: 87.7 vs 82.5): reversed"]),
    ({"1x1": [0.40, 0.90, 0.60], "4x4": [0.50, 0.95, 0.62]}, ["our best point: 4x4", "4x4 above 1x1 (paper: 87.7 vs 82.5): not resolved"]),
    ({"1x1": [0.60, 0.75, 0.90], "4x4": [0.50, 0.72, 0.64]}, ["within the interval of our best 1x1", "not resolved against the paper"]),
    # 4x4's mean (0.617) lies below 1x1's interval [0.785, 0.835], but their paired difference holds 0
    ({"1x1": [0.80, 0.82, 0.81], "4x4": [0.40, 0.95, 0.50]}, ["is below our best 1x1 (0.810 [", "not by more than the interval (1x1 - 4x4",
                                                              "not resolved against the paper"]),
])
def test_ordering_statements_say_whether_the_papers_ordering_holds(ours, expect):
    from lift3dvla.sweeps.report import ordering_statements, summarize

    text = "\n".join(ordering_statements(summarize(_measured_study(ours, {"1x1": 82.5, "4x4": 87.7}))))
    for phrase in expect:
        assert phrase in text, text


def test_a_paper_point_not_measured_yet_is_named_not_replaced_by_a_measured_one():
    from lift3dvla.sweeps.report import ordering_statements, summarize

    paper = {"1": 84.3, "2": 86.1, "4": 86.6, "16": 87.2}
    rows = summarize(_measured_study({"1": [0.80, 0.81, 0.82], "2": [0.70, 0.71, 0.72]}, paper))
    assert [(r["point"], r["n_seeds"], r["paper"]) for r in rows] == [("1", 3, 84.3), ("2", 3, 86.1), ("4", 0, 86.6), ("16", 0, 87.2)]
    text = "\n".join(ordering_statements(rows))
    assert "the paper's best point 16 has no completed trial yet" in text and "point 2 " not in text, text
    rows = summarize(_measured_study({"16": [0.80, 0.81, 0.82], "2": [0.70, 0.71, 0.72]}, paper))
    text = "\n".join(ordering_statements(rows))
    assert "is our best too" in text and "the paper's worst point 1 has no completed trial yet" in text, text


def test_each_step_of_the_papers_ranking_between_measured_points_is_stated():
    from lift3dvla.sweeps.report import ordering_statements, summarize

    paper = {"rgb": 68.2, "2ml": 81.2, "static": 85.8, "full": 88.6}  # static: not measured, so full's neighbour is 2ml
    ours = {"rgb": [0.18, 0.28, 0.04], "2ml": [0.42, 0.40, 0.38], "full": [0.26, 0.30, 0.22]}
    text = "\n".join(ordering_statements(summarize(_measured_study(ours, paper))))
    assert text.count("full above rgb (paper: 88.6 vs 68.2): not resolved") == 1, text  # the ends, stated once
    assert "step of the paper's order: 2ml above rgb (paper: 81.2 vs 68.2): not resolved, the paired interval holds 0" in text, text
    assert "step of the paper's order: full above 2ml (paper: 88.6 vs 81.2): reversed, 2ml is above by more than the interval" in text, text
    assert text.count("step of the paper's order") == 2 and "static" not in text, text
    # The paper's best not measured yet: the steps between the points that are still say where its ranking holds.
    text = "\n".join(ordering_statements(summarize(_measured_study({"rgb": ours["rgb"], "2ml": [0.62, 0.70, 0.58]}, paper))))
    assert "the paper's best point full has no completed trial yet" in text, text
    assert "step of the paper's order: 2ml above rgb (paper: 81.2 vs 68.2): holds, by more than the interval" in text, text


def test_a_screening_reports_every_grid_point_and_a_confirmation_only_its_own():
    from lift3dvla.sweeps.report import summarize

    grid = [{"name": "mask_ratio", "values": [0.2, 0.4, 0.6, 0.8]}]
    for level, expected in (("screening", ["0.2", "0.4", "0.6", "0.8"]), ("confirmation", ["0.4", "0.6"])):
        study = _measured_study({"0.4": [0.8, 0.82]}, {"0.6": "best"})
        study.set_user_attr("definition", {"metric": "rollout/success_mean", "space": grid, "level": level})
        rows = summarize(study)
        assert [r["point"] for r in rows] == expected, level
        assert [r["n_seeds"] for r in rows] == [2 if r["point"] == "0.4" else 0 for r in rows]


COMPONENTS_PAPER = {"rgb": 68.2, "static": 85.8, "full": 88.6}
COMPONENTS_SPACE = [{"name": "component", "choices": {
    "rgb": {"stages": ["finetune", "evaluate"], "finetune": {"model.init_args.observation": "rgb"}},  # no pretraining
    "static": {"pretrain": {"model.init_args.objective": "static"}}, "full": {"pretrain": {"model.init_args.objective": "full"}}}}]


def _components_study(level: str) -> optuna.Study:
    study = _measured_study({"static": [0.83, 0.84, 0.82], "full": [0.80, 0.82, 0.79]}, COMPONENTS_PAPER)
    stages = ["pretrain"] if level == "screening" else ["pretrain", "finetune", "evaluate"]
    study.set_user_attr("definition", {"metric": "probe/mean/object", "space": COMPONENTS_SPACE, "level": level, "stages": stages})
    return study


def test_a_screening_leaves_out_the_points_it_does_not_run_and_the_paper_compares_the_rest(tmp_path, capsys):
    from lift3dvla.sweeps.report import ordering_statements, points_not_run, summarize

    confirmation, screening = _components_study("confirmation"), _components_study("screening")
    assert [r["point"] for r in summarize(confirmation)] == ["rgb", "static", "full"] and points_not_run(confirmation) == []
    assert [r["point"] for r in summarize(screening)] == ["static", "full"] and points_not_run(screening) == ["rgb"]
    # At the screening the paper's worst point is the worst it runs: full (88.6) against static (85.8),
    # below it in every seed (-0.03, -0.02, -0.03).
    text = "\n".join(ordering_statements(summarize(screening)))
    assert "full above static (paper: 88.6 vs 85.8): reversed" in text and "rgb" not in text, text
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    stored = optuna.create_study(study_name="components", storage=url, direction="maximize")
    for key, value in screening.user_attrs.items():
        stored.set_user_attr(key, value)
    for trial in screening.trials:
        stored.add_trial(trial)
    assert report_main(["components", "--storage", url]) == 0
    assert "; not run at this level: rgb)" in capsys.readouterr().out


def test_ordering_follows_the_objectives_direction_and_a_named_best_point():
    from lift3dvla.sweeps.report import ordering_statements, summarize

    losses = {"0.2": [0.10, 0.11, 0.12], "0.6": [0.01, 0.02, 0.015], "0.9": [0.05, 0.06, 0.055]}
    text = "\n".join(ordering_statements(summarize(_measured_study(losses, {"0.6": "best"}, "minimize")), "minimize"))
    assert "our best point: 0.6" in text and "is our best too" in text, text
    one_seed = "\n".join(ordering_statements(summarize(_measured_study({"0.2": [0.3], "0.6": [0.2]}, {"0.6": "best"}))))
    assert "one seed, no interval" in one_seed and "not resolved against the paper" in one_seed, one_seed
    assert "without intervals to compare" in one_seed and "within the interval" not in one_seed, one_seed
    worst_one_seed = "\n".join(ordering_statements(summarize(_measured_study({"1": [0.3], "16": [0.4]}, {"1": 84.3, "16": 87.2}))))
    assert "16 above 1 (paper: 87.2 vs 84.3): not resolved, without intervals to compare" in worst_one_seed, worst_one_seed
    assert ordering_statements([]) == ["no point has a completed trial yet"]


def test_a_paper_that_names_only_its_best_is_checked_against_every_other_point():
    from lift3dvla.sweeps.report import ordering_statements, summarize

    # 0.6 minus each: 0.9 (+0.02, +0.03, +0.02) holds; 0.2 (+0.05, -0.06, +0.01) not resolved;
    # 0.4 (-0.03, -0.04, -0.03) reversed; 0.3 has one common seed and no interval.
    ours = {"0.2": [0.75, 0.86, 0.79], "0.3": [0.70, None, None], "0.4": [0.83, 0.84, 0.83],
            "0.6": [0.80, 0.80, 0.80], "0.9": [0.78, 0.77, 0.78]}
    text = "\n".join(ordering_statements(summarize(_measured_study(ours, {"0.6": "best"}))))
    line = next(s for s in text.splitlines() if "against each other measured point" in s)
    holds, unresolved, reversed_ = line.split("; ")[1:]
    assert holds.startswith("the paper ranks no other): holds") and "0.9 (+0.023 [" in holds and "0.2" not in holds, line
    assert unresolved.startswith("not resolved against 0.2 (+0.000 [") and "0.3 (+0.100 over seeds 0)" in unresolved, line
    assert reversed_.startswith("reversed") and "0.4 (-0.033 [" in reversed_, line
    pooled = summarize(_rollout_study({"0.6": [(20, 50), (21, 50)], "0.9": [(5, 50), (6, 50)]}, {"0.6": "best"}))
    text = "\n".join(ordering_statements(pooled, over="rollouts"))  # 41/100 against 11/100
    assert "(its pooled rate; the paper ranks no other): holds (better by more than the interval) against 0.9 (0.110 [" in text, text
    alone = "\n".join(ordering_statements(summarize(_measured_study({"0.6": [0.8, 0.81]}, {"0.6": "best"}))))
    assert "each other measured point" not in alone, alone  # nothing else measured: no statement


def test_the_report_names_the_trials_trained_in_float32_and_counts_those_without_a_machine(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="mixed", storage=url, direction="maximize")
    machines = {0: {"cpu_bf16": True, "gpu": None, "torch": "2"}, 1: {"cpu_bf16": False, "gpu": None, "torch": "2"},
                2: {"cpu_bf16": False, "gpu": "NVIDIA H100", "torch": "2"}}  # bf16 CPU, float32 CPU, GPU
    for trial in _measured_study({"a": [0.5, 0.52, 0.51], "b": [0.8, 0.82, None]}, {}).trials:
        seed = trial.user_attrs["seed"]
        if not (trial.user_attrs["point"] == "b" and seed == 0):  # b s0: from before machines were recorded
            trial.user_attrs["machine"] = machines[seed]
        study.add_trial(trial)
    assert machines_statement(study) == ("machines: of 5 complete trials 2 trained in float32 on a CPU without bf16 (a s1, b s1), "
                                         "2 in bf16-mixed or on a GPU, 1 not recorded (run before trials recorded their machine)")
    assert report_main(["mixed", "--storage", url]) == 0
    assert machines_statement(study) in capsys.readouterr().out
    uniform = optuna.create_study(study_name="uniform", storage=url, direction="maximize")
    for trial in _measured_study({"a": [0.5, 0.52]}, {}).trials:  # every trial recorded, none in float32: nothing to say
        trial.user_attrs["machine"] = machines[0]
        uniform.add_trial(trial)
    assert machines_statement(uniform) is None
    assert report_main(["uniform", "--storage", url]) == 0 and "machines:" not in capsys.readouterr().out


def test_sweep_report_prints_the_intervals_and_the_statements(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="layers", storage=url, direction="maximize")
    for trial in _measured_study({"1x1": [0.5, 0.52, 0.51], "4x4": [0.8, 0.82, 0.81]}, {"1x1": 82.5, "4x4": 87.7}).trials:
        study.add_trial(trial)
    study.set_user_attr("paper", {"1x1": 82.5, "4x4": 87.7})
    out_csv = tmp_path / "layers.csv"
    assert report_main(["layers", "--storage", url, "--out", str(out_csv)]) == 0
    printed = capsys.readouterr().out
    assert "ci_low" in printed and "- 4x4 above 1x1 (paper: 87.7 vs 82.5): holds" in printed, printed
    header = out_csv.read_text().splitlines()[0]
    assert header.startswith("sweep,point,params,n_seeds,mean,std,ci_low,ci_high,paper")
    out_md = tmp_path / "docs" / "layers.md"
    assert report_main(["layers", "--storage", url, "--markdown", str(out_md)]) == 0
    markdown = out_md.read_text().splitlines()
    table = [line for line in markdown if line.startswith("|")]
    assert table[0].startswith("| point | n_seeds | per_seed | mean | std | ci_low | ci_high | paper") and set(table[1]) == set("|-"), markdown
    # each seed's value beside the summary: what a reader pairs by seed
    assert len(table) == 4 and table[2].startswith("| 1x1 | 3 | s0 0.500, s1 0.520, s2 0.510 | 0.510 | 0.010 |") and all(r.count("|") == table[0].count("|") for r in table)
    assert any(line.startswith("- 4x4 above 1x1 (paper: 87.7 vs 82.5): holds") for line in markdown), markdown


# --- two-level sweeps: the screening by feature probe, the confirmation by rollouts ----------------

LADDER = [0.3, 0.4, 0.5, 0.6, 0.75]  # paper's best 0.5; the ends 0.3 and 0.75


def two_level_sweep(tmp: Path, store_dir: Path, name: str = "levels", **sections) -> Path:
    """The tiny sweep over a five-point mask-ratio grid, in two levels; ``sections`` replace keys."""
    fields = {
        "stages": ["pretrain", "finetune", "evaluate"], "seeds": [0, 1],
        "space": {"mask_ratio": {"stage": "pretrain", "key": "model.init_args.mask_ratio", "values": LADDER}},
        "paper": {0.5: "best"}, "objective": None,
        "screening": {"objective": {"metric": "probe/mean/object", "direction": "maximize"}},
        "confirmation": {"objective": {"metric": "rollout/success_mean", "direction": "maximize"}, "evaluate": {"episodes": 1},
                         "points": ["best", "paper", "ends"]},
    }
    return tiny_sweep(tmp, store_dir, name, **{**fields, **sections})


def _screened(url: str, study: str, values: dict[str, list[float]], failed: tuple[str, ...] = ()) -> None:
    """A screening study as the runner leaves it: a COMPLETE trial per (point, seed), FAIL ones for ``failed``."""
    screen = optuna.create_study(study_name=study, storage=url, direction="maximize")
    screen.set_user_attr("definition", {"metric": "probe/mean/object", "level": "screening",
                                        "space": [{"name": "mask_ratio", "values": LADDER}]})
    distributions = {"mask_ratio": optuna.distributions.CategoricalDistribution(LADDER),
                     "seed": optuna.distributions.CategoricalDistribution([0, 1, 2])}
    for label, seeds in values.items():
        for seed, value in enumerate(seeds):
            screen.add_trial(optuna.trial.create_trial(
                params={"mask_ratio": float(label), "seed": seed}, distributions=distributions, value=value,
                user_attrs={"point": label, "seed": seed}))
    for label in failed:
        screen.add_trial(optuna.trial.create_trial(
            params={"mask_ratio": float(label), "seed": 0}, distributions=distributions, state=TrialState.FAIL,
            user_attrs={"point": label, "seed": 0}))


@pytest.mark.parametrize("values,expect", [
    # 0.3 has the best single trial, 0.4 the best mean over seeds: the mean decides.
    ({"0.3": [0.9, 0.1], "0.4": [0.6, 0.6], "0.6": [0.2, 0.3]}, {"0.3": ["grid end"], "0.4": ["screening's best"],
                                                                  "0.5": ["paper's best"], "0.75": ["grid end"]}),
    # The screening's best is the paper's: one point, both reasons.
    ({"0.5": [0.7, 0.8], "0.6": [0.5, 0.5]}, {"0.3": ["grid end"], "0.5": ["screening's best", "paper's best"],
                                              "0.75": ["grid end"]}),
    # ... or an end of the grid.
    ({"0.3": [0.1, 0.2], "0.75": [0.4, 0.5]}, {"0.3": ["grid end"], "0.5": ["paper's best"],
                                               "0.75": ["screening's best", "grid end"]}),
])
def test_the_confirmation_rolls_out_the_screenings_best_the_papers_and_the_ends(values, expect, tmp_path):
    from lift3dvla.sweeps.levels import confirm

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    _screened(url, "levels-cpu-screen", values, failed=("0.6",))  # a failed trial counts for nothing
    sweep = confirm(load_sweep(two_level_sweep(tmp_path, tmp_path), level="confirmation"), url)
    assert sweep.chosen == expect
    assert sweep.only_points == tuple(expect) and [p.label for p, _ in sweep.cells()] == [p for p in expect for _ in (0, 1)]


def test_points_picked_by_hand_keep_the_reasons_the_selectors_give_them(tmp_path):
    """--points needs no screening; a point the file's selectors name is still reported as what it is."""
    from lift3dvla.sweeps.levels import confirm
    from lift3dvla.sweeps.spec import BY_HAND

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    sweep = load_sweep(two_level_sweep(tmp_path, tmp_path), only_points=["0.4", "0.5", "0.75", "0.6"], level="confirmation")
    before = confirm(sweep, url)  # no storage yet: the file's reasons alone, and no storage file made
    assert before.chosen == {"0.4": [BY_HAND], "0.5": ["paper's best", BY_HAND], "0.75": ["grid end", BY_HAND], "0.6": [BY_HAND]}
    assert not (tmp_path / "optuna.db").exists()
    _screened(url, "levels-cpu-screen", {"0.4": [0.6, 0.6], "0.6": [0.2, 0.3]})
    picked = confirm(sweep, url)
    assert picked.only_points == ("0.4", "0.5", "0.75", "0.6") and [p.label for p, _ in picked.cells()] == [
        p for p in ("0.4", "0.5", "0.6", "0.75") for _ in (0, 1)]
    assert picked.chosen["0.4"] == ["screening's best", BY_HAND] and picked.chosen["0.6"] == [BY_HAND]
    stored = open_study(picked, open_storage(url)).user_attrs["chosen"]  # what sweep-report's `chosen` column reads
    assert stored == {"0.4": ["screening's best"], "0.5": ["paper's best"], "0.75": ["grid end"], "0.6": [BY_HAND]}


def test_a_confirmations_reasons_follow_the_screenings_best_across_runs(tmp_path):
    from dataclasses import replace

    from lift3dvla.sweeps.spec import BY_HAND, EARLIER_BEST

    sweep = load_sweep(two_level_sweep(tmp_path, tmp_path), level="confirmation")
    storage = open_storage(f"sqlite:///{tmp_path / 'optuna.db'}")
    ends = {"0.3": ["grid end"], "0.5": ["paper's best"], "0.75": ["grid end"]}
    runs = [{"0.5": [BY_HAND]},  # picked by hand, then the whole level twice, the best having moved
            {**ends, "0.4": ["screening's best"]},
            {**ends, "0.6": ["screening's best"]}]
    for chosen in runs:
        open_study(replace(sweep, chosen=chosen), storage)
    assert open_study(sweep, storage).user_attrs["chosen"] == {**ends, "0.4": [EARLIER_BEST], "0.6": ["screening's best"]}
    study = open_study(replace(sweep, chosen={"0.4": ["screening's best"]}), storage)  # and back
    assert study.user_attrs["chosen"] == {**ends, "0.4": ["screening's best"], "0.6": [EARLIER_BEST]}
    # By hand the best does not move, and a point a selector chose keeps its reason.
    study = open_study(replace(sweep, chosen={"0.6": [BY_HAND], "0.3": [BY_HAND]}), storage)
    assert study.user_attrs["chosen"] == {**ends, "0.4": ["screening's best"], "0.6": [EARLIER_BEST]}


def test_confirmation_points_follow_the_files_selectors(tmp_path):
    from lift3dvla.sweeps.levels import confirm

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    _screened(url, "named-cpu-screen", {"0.4": [0.3], "0.6": [0.2]})
    confirmation = {"objective": {"metric": "rollout/success_mean"}, "points": ["best", "0.6"]}
    sweep = confirm(load_sweep(two_level_sweep(tmp_path, tmp_path, "named", confirmation=confirmation),
                               level="confirmation"), url)
    assert sweep.chosen == {"0.4": ["screening's best"], "0.6": ["named in the file"]}
    # Without "best" the screening is never read: the file's points alone, before any screening.
    confirmation["points"] = ["ends", "paper"]
    alone = load_sweep(two_level_sweep(tmp_path, tmp_path, "alone", confirmation=confirmation), level="confirmation")
    assert confirm(alone, f"sqlite:///{tmp_path / 'nowhere.db'}").only_points == ("0.3", "0.5", "0.75")


def test_a_confirmation_before_its_screening_has_results_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = two_level_sweep(tmp_path, tmp_path / "no-data-needed")  # refused before validation and the pre-flight
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    argv = [str(path), "--level", "confirmation", "--storage", url]
    err = _refused(capsys, argv, "confirmation.points", "screening study 'levels-cpu-screen'", "no such database file",
                   f"lift3dvla sweep {path} --level screening")
    _screened(url, "levels-cpu-screen", {}, failed=("0.4",))  # the study is there, its one trial failed
    err = _refused(capsys, argv, "confirmation.points", "screening study 'levels-cpu-screen'", "no complete trial")
    assert "levels-cpu-confirm" not in [s.study_name for s in optuna.get_all_study_summaries(url)], err
    assert not (tmp_path / "runs").exists()


def test_sweep_file_levels_refuse_bad_input_naming_the_field(tmp_path, capsys, monkeypatch):
    from lift3dvla.sweeps.spec import SweepError

    monkeypatch.chdir(tmp_path)
    store = tmp_path / "no-data-needed"
    rollout_screen = {"objective": {"metric": "rollout/success_mean", "direction": "maximize"}}
    _fails(capsys, [str(two_level_sweep(tmp_path, store, "a", screening=rollout_screen)), "--dry-run"],
           "screening.objective.metric must be a feature probe's R^2", "probe/mean/object", "'rollout/success_mean'")
    _fails(capsys, [str(two_level_sweep(tmp_path, store, "b", screening={"stages": ["pretrain"]})), "--dry-run"],
           "screening: unknown key(s) stages; allowed: objective, seeds")
    confirmation = {"objective": {"metric": "rollout/success_mean"}, "points": ["best", "worst"]}
    _fails(capsys, [str(two_level_sweep(tmp_path, store, "c", confirmation=confirmation)), "--dry-run"],
           "confirmation.points: unknown worst; allowed: best, paper, ends", "0.3, 0.4")
    no_rollouts = {"objective": {"metric": "rollout/success_mean"}, "stages": ["pretrain", "finetune"]}
    _fails(capsys, [str(two_level_sweep(tmp_path, store, "d", confirmation=no_rollouts)), "--dry-run"],
           "confirmation.stages: the confirmation rolls its points out")
    path = two_level_sweep(tmp_path, store, "e")
    _fails(capsys, [str(path)], "has two levels: give --level screening", "--level confirmation")
    with pytest.raises(SystemExit):  # argparse's choices: "invalid choice: 'screen' (choose from ...)"
        sweep_main([str(path), "--level", "screen"])
    assert "--level: invalid choice: 'screen'" in capsys.readouterr().err
    _fails(capsys, [str(tiny_sweep(tmp_path, store, "f")), "--level", "screening", "--dry-run"], "has no screening or confirmation")
    one_level = yaml.safe_load(path.read_text())
    del one_level["confirmation"]
    (tmp_path / "g.yaml").write_text(yaml.safe_dump(one_level))
    with pytest.raises(SweepError, match="both screening and confirmation sections; it has only screening"):
        load_sweep(tmp_path / "g.yaml", level="screening")
    assert not (tmp_path / "runs").exists()


def test_two_levels_run_in_order_and_the_report_shows_each(small_store_dir, tmp_path, capsys, monkeypatch):
    """The screening's trials (their probe R^2 made up from the mask ratio), then the confirmation on
    the points they choose, its trials recording their rollouts; the report says which level each is."""
    monkeypatch.chdir(tmp_path)
    probe = {0.3: 0.2, 0.4: 0.7, 0.5: 0.5, 0.6: 0.4, 0.75: 0.1}
    rollouts = {0.3: 2, 0.4: 9, 0.5: 6, 0.75: 0}

    def fake_stages(sweep, point, seed, *, metrics, **_):
        ratio = point.params["mask_ratio"]
        metrics["pretrain"] = {"probe/mean/object": probe[ratio] + 0.01 * seed}
        if "evaluate" in point.stages:
            metrics["evaluate"] = {"rollout/success_mean": rollouts[ratio] / 10, "eval/successes": rollouts[ratio],
                                   "eval/episodes": 10}

    monkeypatch.setattr("lift3dvla.sweeps.runner.run_trial_stages", fake_stages)
    path = two_level_sweep(tmp_path, small_store_dir, "both", confirmation={
        "objective": {"metric": "rollout/success_mean"}, "evaluate": {"episodes": 1, "max_steps": 5, "workers": 0}})
    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    assert sweep_main([str(path), "--level", "screening", "--storage", url]) == 0
    assert sweep_main([str(path), "--level", "confirmation", "--storage", url]) == 0
    screen, confirmed = trials_of("both-cpu-screen", url), trials_of("both-cpu-confirm", url)
    assert len(screen) == 10 and all("successes" not in t.user_attrs for t in screen)
    assert sorted({t.user_attrs["point"] for t in confirmed}) == ["0.3", "0.4", "0.5", "0.75"]  # 0.4: the screening's best
    assert all(t.user_attrs["episodes"] == 10 and t.user_attrs["successes"] == rollouts[t.params["mask_ratio"]] for t in confirmed)
    capsys.readouterr()
    assert report_main(["both-cpu-screen", "--storage", url]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("study both-cpu-screen, screening level (probe/mean/object") and "wilson" not in printed, printed
    out_csv = tmp_path / "confirm.csv"
    assert report_main(["both-cpu-confirm", "--storage", url, "--out", str(out_csv)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("study both-cpu-confirm, confirmation level of the screening study both-cpu-screen"), printed
    assert "pooled rollouts (Wilson intervals):" in printed and "screening's best" in printed, printed
    # The made-up probe and rollouts rank the points alike: the report reads the screening's metric from its study.
    assert "the screening's probe/mean/object against the rollouts, over 8 trials" in printed and "they rank alike" in printed, printed
    import csv

    rows = {r["point"]: r for r in csv.DictReader(out_csv.open())}
    assert rows["0.4"]["successes"] == "18" and rows["0.4"]["episodes"] == "20" and rows["0.4"]["level"] == "confirmation"


def test_a_confirmation_fine_tunes_the_encoder_its_screening_pretrained(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}"
    path = two_level_sweep(tmp_path, small_store_dir, "handover",  # reach's object does not move: the hand's R^2
                           screening={"objective": {"metric": "probe/mean/hand", "direction": "maximize"}}, confirmation={
        "objective": {"metric": "rollout/success_mean"}, "evaluate": {"episodes": 1, "max_steps": 5, "workers": 0}})
    assert sweep_main([str(path), "--level", "screening", "--points", "0.5"]) == 0
    screened = {t.params["seed"]: t for t in trials_of("handover-cpu-screen", url)}
    (Path(screened[1].user_attrs["log_dir"]) / "pretrain/checkpoints/encoder.pt").unlink()  # as on a machine without seed 1's runs/
    assert sweep_main([str(path), "--level", "confirmation", "--points", "0.5"]) == 0
    confirmed = {t.params["seed"]: t for t in trials_of("handover-cpu-confirm", url)}
    assert all(t.state == TrialState.COMPLETE for t in confirmed.values())
    handed = confirmed[0]
    assert handed.user_attrs["stage_reused_from"] == {"pretrain": f"handover-cpu-screen trial {screened[0].number}"}
    assert handed.user_attrs["metrics"]["pretrain"] == screened[0].user_attrs["metrics"]["pretrain"]
    encoder = Path(screened[0].user_attrs["log_dir"]) / "pretrain/checkpoints/encoder.pt"
    assert f"--model.init_args.encoder_path={encoder}" in handed.user_attrs["config"]["finetune"]
    assert not (Path(handed.user_attrs["log_dir"]) / "pretrain").exists() and (Path(handed.user_attrs["log_dir"]) / "finetune").is_dir()
    ran = confirmed[1]  # its screening encoder is gone: pretrained again
    assert "stage_reused_from" not in ran.user_attrs and (Path(ran.user_attrs["log_dir"]) / "pretrain/checkpoints/encoder.pt").is_file()


@pytest.mark.slow  # three subprocess fits
def test_a_screening_encoder_missing_here_is_pretrained_again_from_its_trials_command(small_store_dir, tmp_path, monkeypatch, stages_in_process):
    """scripts/representation_rows.sh's ``screening_encoder`` (layers x stride's stage-1 encoder): on a machine
    with the study's snapshot but not its runs/, the trial's recorded pretrain reruns, resumably, into its own dir."""
    monkeypatch.chdir(tmp_path)
    path = two_level_sweep(tmp_path, small_store_dir, "rebuild",
                           screening={"objective": {"metric": "probe/mean/hand", "direction": "maximize"}})
    assert sweep_main([str(path), "--level", "screening", "--points", "0.5", "--seeds", "0"]) == 0
    (trial,) = trials_of("rebuild-cpu-screen", f"sqlite:///{tmp_path / 'runs/sweeps/optuna.db'}")
    pretrain = Path(trial.user_attrs["log_dir"]) / "pretrain"
    shutil.rmtree(trial.user_attrs["log_dir"])  # as on a machine that has the snapshot only

    def screening_encoder(dry_run: str = "") -> subprocess.CompletedProcess:
        command = f"source {ROOT / 'scripts/representation_rows.sh'}; screening_encoder rebuild-cpu-screen mask_ratio 0.5 0"
        return subprocess.run(["bash", "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                              env={**os.environ, "PYTHON": sys.executable, "DRY_RUN": dry_run})

    encoder = (pretrain / "checkpoints/encoder.pt").resolve()
    dry = screening_encoder(dry_run="1")  # names the encoder and says it would be rebuilt; runs nothing
    assert dry.returncode == 0 and dry.stdout.strip() == str(encoder) and "pretrains it again" in dry.stderr, dry.stderr
    assert not pretrain.exists()

    rebuilt = screening_encoder()
    assert rebuilt.returncode == 0 and rebuilt.stdout.strip() == str(encoder) and encoder.is_file(), rebuilt.stderr
    recorded = trial.user_attrs["metrics"]["pretrain"]["probe/mean/hand"]
    assert "probe/mean/hand" in rebuilt.stderr and f"(the trial's: {recorded})" in rebuilt.stderr
    assert not (pretrain / "REBUILDING").exists()
    log = Path(f"{pretrain}.log")
    fitted = log.read_text()

    again = screening_encoder()  # done: reused, nothing runs
    assert again.returncode == 0 and again.stdout.strip() == str(encoder) and log.read_text() == fitted, again.stderr

    (pretrain / "REBUILDING").touch()  # a rebuild cut off: it runs again, from the fit's last.ckpt
    resumed = screening_encoder()
    assert resumed.returncode == 0 and resumed.stdout.strip() == str(encoder), resumed.stderr
    assert len(log.read_text()) > len(fitted) and "Restoring states from the checkpoint" in log.read_text()[len(fitted):]
    assert not (pretrain / "REBUILDING").exists()


def _rollout_study(rollouts: dict[str, list[tuple[int, int]]], paper: dict) -> optuna.Study:
    """An in-memory confirmation study: per point, (successes, episodes) of each seed's trial."""
    study = optuna.create_study(study_name="confirm", direction="maximize")
    study.set_user_attr("paper", paper)
    study.set_user_attr("definition", {"metric": "rollout/success_mean", "space": [], "level": "confirmation"})
    distributions = {"point": optuna.distributions.CategoricalDistribution(list(rollouts)),
                     "seed": optuna.distributions.CategoricalDistribution(list(range(10)))}
    for label, seeds in rollouts.items():
        for seed, (successes, episodes) in enumerate(seeds):
            study.add_trial(optuna.trial.create_trial(
                params={"point": label, "seed": seed}, distributions=distributions, value=successes / episodes,
                user_attrs={"point": label, "seed": seed, "successes": successes, "episodes": episodes}))
    return study


def test_rollouts_pool_over_seeds_into_a_wilson_interval():
    from lift3dvla.sweeps.report import summarize

    rows = {r["point"]: r for r in summarize(_rollout_study({"a": [(3, 10), (4, 10), (5, 10)], "b": [(0, 10)] * 3}, {}))}
    # Wilson 95% at 12 of 30 and 0 of 30, by hand (and the brute-force inversion of the score test).
    assert (rows["a"]["successes"], rows["a"]["episodes"], rows["a"]["rate"]) == (12, 30, pytest.approx(0.4))
    assert (rows["a"]["wilson_low"], rows["a"]["wilson_high"]) == pytest.approx((0.24590, 0.57680), abs=5e-5)
    assert (rows["b"]["wilson_low"], rows["b"]["wilson_high"]) == pytest.approx((0.0, 0.11352), abs=5e-5)
    assert rows["a"]["level"] == "confirmation"
    probe_only = summarize(_measured_study({"a": [0.5, 0.6]}, {}))[0]
    assert probe_only["episodes"] == probe_only["wilson_low"] == ""  # no rollouts, no Wilson interval


def test_ordering_over_pooled_rollouts_uses_the_wilson_intervals():
    # Seeds that disagree (t interval over three seeds: wide) but 23/30 against 6/30 rollouts pooled.
    from lift3dvla.sweeps.report import format_table, ordering_statements, summarize

    rows = summarize(_rollout_study({"1x1": [(0, 10), (6, 10), (0, 10)], "4x4": [(10, 10), (3, 10), (10, 10)]},
                                    {"1x1": 82.5, "4x4": 87.7}))
    over_seeds = "\n".join(ordering_statements(rows))
    pooled = "\n".join(ordering_statements(rows, over="rollouts"))
    assert "4x4 above 1x1 (paper: 87.7 vs 82.5): not resolved" in over_seeds, over_seeds
    assert "4x4 above 1x1 (paper: 87.7 vs 82.5): holds" in pooled and "4x4 (0.767 [" in pooled, pooled
    reversed_ = summarize(_rollout_study({"1x1": [(27, 30)], "4x4": [(3, 30)]}, {"1x1": 82.5, "4x4": 87.7}))
    text = "\n".join(ordering_statements(reversed_, over="rollouts"))
    assert "our best point: 1x1" in text and "does not hold" in text and "reversed" in text, text
    assert ordering_statements(summarize(_measured_study({"a": [0.5]}, {})), over="rollouts") == ["no point has recorded rollouts"]
    table = format_table(rows, markdown=True)  # a seed's successes of its rollouts, not its rate
    assert "| 1x1 | 3 | s0 0/10, s1 6/10, s2 0/10 |" in table and "| 4x4 | 3 | s0 10/10, s1 3/10, s2 10/10 |" in table, table


def test_a_tie_for_the_best_point_is_said_and_the_papers_best_among_the_tied_is_the_one_compared():
    # Depth 1 and 16 at 43 of 100 each (23 + 20 against 25 + 18): neither is our best alone.
    from lift3dvla.sweeps.report import ordering_statements, summarize

    paper = {"1": 84.3, "16": 87.2}
    rows = summarize(_rollout_study({"1": [(23, 50), (20, 50)], "16": [(25, 50), (18, 50)]}, paper))
    for over in ("seeds", "rollouts"):
        text = "\n".join(ordering_statements(rows, over=over))
        assert "our best point: 16 (0.430 [" in text and "), tied with 1 (0.430 [" in text, text
        assert "the paper's best point 16 (0.430 [" in text and "is our best too, tied with 1" in text, text
        assert "16 above 1 (paper: 87.2 vs 84.3): not resolved" in text and "-0.000" not in text, text
    # A tie the paper's best is not part of: the first in grid order, the other named beside it.
    rows = summarize(_rollout_study({"2": [(20, 50)], "4": [(20, 50)], "16": [(10, 50)]}, {"16": 87.2, "2": 86.1}))
    text = "\n".join(ordering_statements(rows, over="rollouts"))
    assert "our best point: 2 (0.400 [" in text and "tied with 4 (0.400 [" in text and "16 (0.200" in text, text
    assert "tied with" not in "\n".join(ordering_statements(summarize(_rollout_study({"1": [(21, 50)], "16": [(20, 50)]}, paper))))


def _confirmation_trials(probes_and_successes, reused=()):
    """Complete confirmation trials with a recorded pretraining probe and 50 rollouts each; those in
    ``reused`` recorded from another study's trial, and one RGB trial with no pretraining."""
    trials = []
    for i, (probe, successes) in enumerate(probes_and_successes):
        extra = {"reused_from": "other-confirm trial 0"} if i in reused else {}
        trials.append(optuna.trial.create_trial(value=successes / 50, user_attrs={
            "point": str(i), "seed": 0, "successes": successes, "episodes": 50, **extra,
            "metrics": {"pretrain": {"probe/mean/object": probe}, "evaluate": {"rollout/success_mean": successes / 50}}}))
    trials.append(optuna.trial.create_trial(value=0.1, user_attrs={"point": "rgb", "seed": 0, "successes": 5, "episodes": 50,
                                                                   "metrics": {"evaluate": {"rollout/success_mean": 0.1}}}))
    return trials


def test_the_screenings_objective_is_ranked_against_the_rollouts_with_an_interval():
    from scipy.stats import norm

    from lift3dvla.sweeps.report import screening_against_rollouts, screening_pairs, screening_statement

    data = [(0.78, 13), (0.83, 21), (0.81, 27), (0.82, 22), (0.71, 20), (0.84, 25)]
    trials = _confirmation_trials(data + [(0.80, 40)], reused={6})
    assert [(p["point"], p["objective"], p["successes"]) for p in screening_pairs(trials, "probe/mean/object")] == \
        [(str(i), probe, successes) for i, (probe, successes) in enumerate(data)]
    found = screening_against_rollouts(trials, "probe/mean/object")
    # Brute force: Pearson's r of the ranks (no ties here), and Fisher's z by hand.
    def ranks(values):
        return [sorted(values).index(v) + 1 for v in values]
    a, b = ranks([p for p, _ in data]), ranks([s for _, s in data])
    mean = (len(data) + 1) / 2
    rho = sum((x - mean) * (y - mean) for x, y in zip(a, b)) / sum((x - mean) ** 2 for x in a)
    half = norm.ppf(0.975) * ((1 + rho**2 / 2) / (len(data) - 3)) ** 0.5
    assert found["n"] == 6 and found["rho"] == pytest.approx(rho)  # the reused trial and the RGB one are left out
    assert (found["low"], found["high"]) == pytest.approx((math.tanh(math.atanh(rho) - half), math.tanh(math.atanh(rho) + half)))
    assert f"Spearman {rho:+.2f} [" in screening_statement(found, "probe/mean/object") and "not resolved" in screening_statement(found, "m")
    # Successes flipped: the correlation flips; eight trials in one order resolve it.
    flipped = screening_against_rollouts(_confirmation_trials([(p, 50 - s) for p, s in data]), "probe/mean/object")
    assert flipped["rho"] == pytest.approx(-rho)
    aligned = screening_against_rollouts(_confirmation_trials([(0.7 + i / 100, 10 + i) for i in range(8)]), "probe/mean/object")
    assert aligned["rho"] == pytest.approx(1.0) and "rank alike by more than the interval" in screening_statement(aligned, "m")
    against = screening_against_rollouts(_confirmation_trials([(0.7 + i / 100, 30 - i) for i in range(8)]), "probe/mean/object")
    assert "rank oppositely by more than the interval" in screening_statement(against, "m")
    assert screening_against_rollouts(_confirmation_trials(data[:3]), "probe/mean/object") is None
    constant = screening_against_rollouts(_confirmation_trials([(p, 20) for p, _ in data]), "probe/mean/object")
    assert math.isnan(constant["rho"]) and "no ranking" in screening_statement(constant, "m")


def test_a_paired_rollout_difference_is_never_narrower_than_the_rollouts_sampling_noise():
    # Whole successes: 2x1 is 2 of 40 below 4x1 in both seeds, so the per-seed differences' sample
    # variance is 0 and the t interval alone is [-0.05, -0.05]: "reversed" from two rollouts a seed.
    from scipy.stats import norm, ttest_rel

    from lift3dvla.sweeps.report import ordering_statements, paired_difference, summarize

    paper, z = {"4x1": 84.0, "2x1": 84.3}, norm.ppf(0.975)
    rows = {r["point"]: r for r in summarize(_rollout_study({"2x1": [(7, 40), (7, 40)], "4x1": [(9, 40), (9, 40)]}, paper))}
    difference = paired_difference(rows["2x1"], rows["4x1"])
    rate_a, rate_b = 8 / 42, 10 / 42  # Agresti-Caffo: one success and one failure added to each seed's rollouts
    half = z * (2 * (rate_a * (1 - rate_a) / 42 + rate_b * (1 - rate_b) / 42)) ** 0.5 / 2
    assert difference["mean"] == pytest.approx(-0.05)
    assert (difference["low"], difference["high"]) == pytest.approx((-0.05 - half, -0.05 + half))
    text = "\n".join(ordering_statements(list(rows.values())))
    assert "2x1 above 4x1 (paper: 84.3 vs 84): not resolved, the paired interval holds 0" in text, text
    own = z * (2 * rate_b * (1 - rate_b) / 42) ** 0.5 / 2  # 4x1's own interval over its two tied seeds
    assert (rows["4x1"]["ci_low"], rows["4x1"]["ci_high"]) == pytest.approx((0.225 - own, 0.225 + own))
    # A difference far beyond the rollouts' noise stays resolved, and where the seeds disagree more than
    # the rollouts' noise the t interval (scipy's paired t test) is the wider one and is kept.
    far = summarize(_rollout_study({"2x1": [(5, 40), (6, 40)], "4x1": [(35, 40), (36, 40)]}, paper))
    assert "2x1 above 4x1 (paper: 84.3 vs 84): reversed" in "\n".join(ordering_statements(far))
    a, b = [(2, 40), (30, 40), (12, 40)], [(1, 40), (20, 40), (11, 40)]
    spread = {r["point"]: r for r in summarize(_rollout_study({"a": a, "b": b}, {}))}
    reference = ttest_rel([x / 40 for x, _ in a], [x / 40 for x, _ in b]).confidence_interval()
    got = paired_difference(spread["a"], spread["b"])
    assert (got["low"], got["high"]) == pytest.approx((reference.low, reference.high))
    assert summarize(_measured_study({"a": [0.5, 0.6]}, {}))[0]["seed_rollouts"] == ""  # a probe has no rollouts


def test_eval_metrics_count_every_tasks_rollouts(tmp_path):
    from lift3dvla.sweeps.stages import eval_metrics

    summary = {"overall": {"success_rate": 0.45}, "per_task": {"reach": {"successes": 7, "episodes": 10},
                                                               "button-press": {"successes": 2, "episodes": 10}}}
    (tmp_path / "eval.json").write_text(json.dumps(summary))
    got = eval_metrics(tmp_path / "eval.json")
    assert (got["eval/successes"], got["eval/episodes"], got["rollout/success_mean"]) == (9, 20, 0.45)
