"""A trial's stages, each a fresh ``lift3dvla`` subprocess (memory and crashes stay contained):
pretrain (GC-MAE, writes ``encoder.pt``) -> finetune (the policy, logs ``rollout/success_mean``)
-> evaluate (``lift3dvla eval``, writes ``eval.json``). Logs go to ``<save_dir>/trial_<n>/<stage>/``."""

from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import yaml

from lift3dvla.sweeps.spec import Point, Sweep

PROJECT_ROOT = Path(__file__).resolve().parents[2]
PRUNING_CALLBACK = "lift3dvla.sweeps.pruning.OptunaPruning"
RUNNER_EVAL = ("ckpt", "out", "no-progress")  # eval options the runner sets itself
STORAGE_ENV = "LIFT3DVLA_SWEEP_STORAGE"


class StageFailed(RuntimeError):
    """A stage exited non-zero; the message holds the end of its log."""

    def __init__(self, stage: str, returncode: int, log: Path) -> None:
        text = log.read_text(errors="replace") if log.exists() else ""
        super().__init__(f"{stage} exited with status {returncode}: {_first_error(text)}\n(full log: {log})")
        self.stage, self.returncode = stage, returncode


def _first_error(log: str) -> str:
    """The first exception line of a traceback (the cause, before any re-raise wraps it), else the last line."""
    lines = [line.strip() for line in log.splitlines() if line.strip()]
    errors = [line for line in lines if re.match(r"^[\w.]*(Error|Exception|Interrupt|Pruned)\b.*:", line)]
    return errors[0] if errors else (lines[-1] if lines else "(no output)")


def resolve_config(path: str) -> Path | None:
    """A config file from the current directory, else from the project root."""
    for candidate in (Path(path), PROJECT_ROOT / path):
        if candidate.is_file():
            return candidate
    return None


def merged_config(files: list[str]) -> dict:
    """A stage's config files merged in order, as ``-c a -c b`` reads them: later keys win, mappings are
    merged key by key; a file that is missing or not a mapping adds nothing."""
    merged: dict = {}

    def merge(into: dict, update: dict) -> None:
        for key, value in update.items():
            if isinstance(value, dict) and isinstance(into.get(key), dict):
                merge(into[key], value)
            else:
                into[key] = value

    for file in files:
        path = resolve_config(file)
        loaded = yaml.safe_load(path.read_text()) if path is not None else None
        if isinstance(loaded, dict):
            merge(merged, loaded)
    return merged


MISSING = object()  # config_value's answer for a key the config does not hold


def config_value(config: dict, dotted: str) -> Any:
    """``config["model"]["init_args"]["mask_ratio"]`` for ``"model.init_args.mask_ratio"``, else MISSING."""
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return MISSING
        node = node[part]
    return node


def cli_value(value: Any) -> str:
    """An override value as jsonargparse reads it from the command line."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    return json.dumps(value) if isinstance(value, (dict, list)) else str(value)


def option_name(name: str) -> str:
    """An eval option's command-line form: ``max_steps`` -> ``--max-steps``."""
    return "--" + name.replace("_", "-")


def fit_args(sweep: Sweep, point: Point, stage: str, *, seed: int, save_dir: str, trial: int, trial_id: int,
             encoder: str | None) -> list[str]:
    """``fit`` arguments of a pretrain or finetune stage: base configs, overrides, the last configs (a smoke
    run's), seed, logger, pruning."""
    args = ["fit"]
    for config in sweep.configs[stage]:
        args += ["-c", str(resolve_config(config) or config)]
    args += [f"--{key}={cli_value(value)}" for key, value in point.overrides.get(stage, [])]
    for config in sweep.last_configs.get(stage, []):
        args += ["-c", str(resolve_config(config) or config)]
    if stage == "finetune" and encoder is not None:
        args.append(f"--model.init_args.encoder_path={encoder}")
    args += [f"--seed_everything={seed}", f"--trainer.logger.init_args.save_dir={save_dir}",
             f"--trainer.logger.init_args.name=trial_{trial}", f"--trainer.logger.init_args.version={stage}"]
    last_fit = [s for s in point.stages if s != "evaluate"][-1]
    if sweep.pruner is not None and stage == last_fit:  # the stage that logs the objective reports it
        # The storage URL (it may hold a password) reaches the callback through STORAGE_ENV, not argv.
        args += [f"--trainer.callbacks+={PRUNING_CALLBACK}", f"--trainer.callbacks.study_name={sweep.study}", f"--trainer.callbacks.trial_id={trial_id}",
                 f"--trainer.callbacks.monitor={sweep.metric}"]
    return args


def eval_options(sweep: Sweep, point: Point) -> dict[str, Any]:
    return {**sweep.evaluate, **dict(point.overrides.get("evaluate", []))}


def eval_args(sweep: Sweep, point: Point, ckpt: str, out: str) -> list[str]:
    args = ["eval", "--ckpt", ckpt, "--out", out, "--no-progress"]
    for name, value in eval_options(sweep, point).items():
        args += [option_name(name), ",".join(map(str, value)) if isinstance(value, list) else cli_value(value)]
    return args


try:  # looked up here: between fork and exec only a plain foreign call is safe
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _PRCTL = None


def _die_with_parent() -> None:
    # A killed sweep must not leave its trainings running (Linux's PR_SET_PDEATHSIG = 1).
    if _PRCTL is not None:
        _PRCTL(1, int(signal.SIGKILL))


def stage_env(storage: str, threads: int | None = None) -> dict[str, str]:
    """A stage process's environment: this one's, the storage (the pruning callback reports to it) and,
    with ``threads``, ``OMP_NUM_THREADS`` unless the user set it: fits sharing the cores must not each
    start a thread per core, or every parallel op waits on a descheduled thread
    (``benchmarks/sweep_workers.py``)."""
    env = {**os.environ, STORAGE_ENV: storage}
    if threads is not None:
        env.setdefault("OMP_NUM_THREADS", str(threads))
    return env


def run_stage(stage: str, args: list[str], log: Path, storage: str, threads: int | None = None) -> None:
    """Run ``lift3dvla <args>`` with its output in ``log`` (``threads``: see ``stage_env``); raise
    StageFailed on a non-zero exit."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as out:
        out.write("$ lift3dvla " + " ".join(args) + "\n")
        out.flush()
        code = subprocess.run([sys.executable, "-m", "lift3dvla.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                              stdin=subprocess.DEVNULL, env=stage_env(storage, threads),
                              preexec_fn=_die_with_parent if _PRCTL else None).returncode
    if code != 0:
        raise StageFailed(stage, code, log)


AT_START = "@step0"  # suffix of a scalar's value at step 0, before any training (``scalars``)


def scalars(log_dir: Path) -> dict[str, float]:
    """The last value of every TensorBoard scalar under ``log_dir``; for a scalar logged at step 0 and
    again later, also its step-0 value as ``<tag>@step0`` (e.g. the FeatureProbe's untrained encoder:
    the start the report measures a trial's gain from)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(log_dir), size_guidance={"scalars": 0}).Reload()
    values = {}
    for tag in events.Tags()["scalars"]:
        logged = events.Scalars(tag)
        values[tag] = float(logged[-1].value)
        if len(logged) > 1 and logged[0].step == 0:
            values[tag + AT_START] = float(logged[0].value)
    return values


def eval_metrics(path: Path) -> dict[str, float]:
    """eval.json's overall success rate, under the name the training rollouts log it, and its rollouts
    counted over every task (``eval/successes`` of ``eval/episodes``: the report's Wilson interval)."""
    summary = json.loads(path.read_text())
    overall = float(summary["overall"]["success_rate"])
    tasks = summary["per_task"].values()
    return {"rollout/success_mean": overall, "eval/success_rate": overall,
            "eval/successes": float(sum(t["successes"] for t in tasks)), "eval/episodes": float(sum(t["episodes"] for t in tasks))}


CUT_OFF_CKPT = "cut-off.ckpt"  # a copied fit's checkpoint, renamed out of the way of the fit going on from it


def cut_off_checkpoint(checkpoints: Path) -> Path | None:
    """The checkpoint a fit copied from a cut-off trial goes on from: its ``last.ckpt``, newer than a
    ``cut-off.ckpt`` (the one an earlier resume went on from) where both are there; None without either."""
    return next((path for path in (checkpoints / "last.ckpt", checkpoints / CUT_OFF_CKPT) if path.is_file()), None)


def run_trial_stages(sweep: Sweep, point: Point, seed: int, *, save_dir: Path, trial: int, trial_id: int,
                     storage: str, metrics: dict[str, dict[str, float]], commands: dict[str, list[str]],
                     on_stage: Callable[[str], None] = lambda stage: None,
                     reuse: Callable[[str], tuple[Path, dict[str, float], list[str]] | None] = lambda stage: None,
                     threads: int | None = None) -> None:
    """Run the point's stages in order, filling in each stage's metrics and command as it goes (so a
    failed trial still records what it ran). ``reuse(stage)`` may hand over a pretrain stage another
    trial ran with the same inputs: (its log directory, its metrics, its command); it is then not run.
    A fit stage whose directory already holds a checkpoint (``cut_off_checkpoint``) resumes from it
    (``Run`` copies there the fits of a trial a killed sweep cut off).
    ``threads``: each stage process's torch threads (``stage_env``)."""
    trial_dir = save_dir / f"trial_{trial}"
    encoder = ckpt = None
    for stage in point.stages:
        on_stage(stage)
        if stage == "pretrain" and (donor := reuse(stage)) is not None:
            log_dir, metrics[stage], commands[stage] = donor
            encoder = str(log_dir / "checkpoints" / "encoder.pt")
            continue
        log_dir = trial_dir / stage
        if stage == "evaluate":
            out = trial_dir / "eval.json"
            commands[stage] = eval_args(sweep, point, str(ckpt), str(out))
            run_stage(stage, commands[stage], trial_dir / "evaluate.log", storage, threads)
            metrics[stage] = eval_metrics(out)
            continue
        commands[stage] = fit_args(sweep, point, stage, seed=seed, save_dir=str(save_dir), trial=trial,
                                   trial_id=trial_id, encoder=encoder)
        # A fit whose checkpoint is here already (copied from the trial a killed sweep cut off) goes on from it;
        # the command recorded is the one that reproduces it from the start. The checkpoint is renamed first:
        # a ModelCheckpoint takes over no state saved in another directory, so beside a copied last.ckpt it
        # would write last-v1.ckpt, and evaluation and a later resume would read the copy's old weights.
        checkpoints = log_dir / "checkpoints"
        resume = []
        if (cut_off := cut_off_checkpoint(checkpoints)) is not None:
            cut_off = cut_off.replace(checkpoints / CUT_OFF_CKPT)
            resume = ["--ckpt_path", str(cut_off)]
        run_stage(stage, commands[stage] + resume, trial_dir / f"{stage}.log", storage, threads)
        if resume and not (checkpoints / "last.ckpt").exists():  # the copied fit had finished: nothing was left to save
            (checkpoints / CUT_OFF_CKPT).replace(checkpoints / "last.ckpt")
        metrics[stage] = scalars(log_dir)
        if stage == "pretrain":
            encoder = str(checkpoints / "encoder.pt")
            if not Path(encoder).is_file():
                raise RuntimeError(f"pretrain wrote no {encoder}: its config needs the EncoderExport callback")
        else:
            ckpt = checkpoints / "last.ckpt"
            if "evaluate" in point.stages and not ckpt.is_file():
                raise RuntimeError(f"finetune wrote no {ckpt}: its config needs a ModelCheckpoint with save_last")
