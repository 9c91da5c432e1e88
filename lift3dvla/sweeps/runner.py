"""The sweep runner: workers claim (point, seed) cells one at a time under the claim lock, run the
cell's stages in subprocesses and record the outcome as an Optuna trial.

A cell is done once it has a COMPLETE or PRUNED trial, and taken while it has a RUNNING one whose
heartbeat is fresh; a trial left RUNNING by a killed sweep goes stale after three missed beats, is
failed (its ``error`` says so), and its cell runs again. A cell that failed in this run is not retried
in it (the study goes on); a rerun of the command retries it once.

A cell that computes what a COMPLETE trial of any study in the storage already computed (the same
``reuse_key``: stages, config files by content, the overrides that change them, seed) is recorded
from that trial without running (``reused_from`` names it): the ablations' grids share the preset's
point (mask ratio 0.6 = decoder depth 4 = the full objective), three GC-MAE fits a seed otherwise.
Likewise a point's first stage, when it is ``pretrain`` and a COMPLETE trial ran that stage alone
with the same inputs (``stage_key``: a screening trial) and its ``encoder.pt`` is on this machine, is
taken from that trial (``stage_reused_from``): a confirmation fine-tunes the encoders its screening
pretrained (GC-MAE fits are deterministic for a seed) instead of pretraining each point again.
A cell whose earlier trial a killed sweep cut off (failed as stale) goes on from that trial's last
checkpoints where they are on this machine (``resumed_from``). Each trial records its ``machine``
(``this_machine``: bf16 or float32 on CPU, GPU, torch).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

import optuna
from optuna.trial import TrialState

from lift3dvla.errors import first_line
from lift3dvla.sweeps.spec import Param, Point, Sweep
from lift3dvla.sweeps.stages import (StageFailed, config_value, cut_off_checkpoint, eval_options, merged_config, resolve_config,
                                     run_trial_stages)
from lift3dvla.sweeps.storage import claim_lock

log = logging.getLogger(__name__)
TAKEN = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)


def cell_key(params: dict) -> str:
    return json.dumps(params, sort_keys=True)


def reuse_key(sweep: Sweep, point: Point, seed: int) -> str:
    """What a trial computes, whatever its study: its stages, each fit stage's config files (by content),
    the overrides that change them (the last of a repeated key; one equal to the files' own value is
    dropped), the evaluation's options and the seed."""
    fit_stages = [stage for stage in point.stages if stage != "evaluate"]
    key: dict = {"stages": list(point.stages), "seed": seed, "configs": {}, "overrides": {}}
    for stage in fit_stages:
        files = [*sweep.configs.get(stage, []), *sweep.last_configs.get(stage, [])]
        key["configs"][stage] = [hashlib.sha256(path.read_bytes()).hexdigest() if (path := resolve_config(f)) else f for f in files]
        merged = merged_config(sweep.configs.get(stage, []))
        last = dict(point.overrides.get(stage, []))
        key["overrides"][stage] = sorted((name, json.dumps(value, default=str)) for name, value in last.items()
                                         if sweep.last_configs.get(stage) or config_value(merged, name) != value)
    if "evaluate" in point.stages:
        key["evaluate"] = json.dumps(eval_options(sweep, point), sort_keys=True, default=str)
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def stage_key(sweep: Sweep, point: Point, seed: int, stage: str) -> str:
    """What the point's first stage computes (its inputs are its configs, overrides and seed alone): the
    ``reuse_key`` of that stage as a point of its own, so a trial that ran only it (a screening's
    pretraining) has this key as its ``reuse_key``."""
    return reuse_key(sweep, replace(point, stages=(stage,)), seed)


@dataclass
class Run:
    """One invocation of ``lift3dvla sweep``: its workers share the budget and the run id."""

    sweep: Sweep
    study: optuna.Study
    storage: optuna.storages.RDBStorage
    storage_url: str
    save_dir: Path
    max_trials: int | None = None
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    started: int = 0
    counts: dict = field(default_factory=dict)
    failed: list = field(default_factory=list)  # (trial number, first line of its error) of this run's failed trials
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def _take_budget(self) -> bool:
        with self._lock:
            if self.max_trials is not None and self.started >= self.max_trials:
                return False
            self.started += 1
            return True

    def _give_back(self) -> None:
        with self._lock:
            self.started -= 1

    def _count(self, number: int, state: TrialState, error: str | None) -> None:
        with self._lock:
            self.counts[state.name] = self.counts.get(state.name, 0) + 1
            if state == TrialState.FAIL:
                self.failed.append((number, first_line(error or "(no error recorded)")))

    def _claim(self) -> tuple[optuna.Trial, Point, int] | str:
        """A new trial for the next free cell, or "wait" (cells run elsewhere) / "done"."""
        with claim_lock(self.storage, self.sweep.study):
            fail_stale_trials(self.study, self.storage, self.run_id)
            trials = self.study.get_trials(deepcopy=False)
            mine = lambda t: t.user_attrs.get("run") == self.run_id  # noqa: E731
            if self.sweep.sampler["name"] == "tpe":
                budget = int(self.sweep.sampler.get("n_trials", 20))
                if sum(t.state in TAKEN or mine(t) for t in trials) >= budget:
                    return "done"
                trial = self.study.ask()
                params = {p.name: _suggest(trial, p) for p in self.sweep.space}
                point, seed = self.sweep.point(params), self.sweep.seeds[0]
                self._mark(trial, point, seed)
                return trial, point, seed
            for _ in range(sum(t.state == TrialState.WAITING for t in trials)):
                # Queued by a sweep killed between enqueue and ask: retire it, so no later ask pops a taken cell.
                self.study.tell(self.study.ask(), state=TrialState.FAIL)
            by_cell: dict[str, list] = {}
            for t in trials:
                by_cell.setdefault(t.user_attrs.get("cell"), []).append(t)
            running = False
            for point, seed in self.sweep.cells():
                previous = by_cell.get(cell_key({**point.params, "seed": seed}), [])
                running |= any(t.state == TrialState.RUNNING for t in previous)
                if any(t.state in TAKEN or (t.state == TrialState.FAIL and mine(t)) for t in previous):
                    continue
                self.study.enqueue_trial({**point.params, "seed": seed})
                trial = self.study.ask()  # pops the queue while the lock is held; suggestions return its params
                point = self.sweep.point({p.name: _suggest(trial, p) for p in self.sweep.space})
                seed = trial.suggest_categorical("seed", list(self.sweep.seeds))
                self._mark(trial, point, seed)
                return trial, point, seed
            return "wait" if running else "done"

    def _mark(self, trial: optuna.Trial, point: Point, seed: int) -> None:
        self.storage.record_heartbeat(trial._trial_id)
        for key, value in {"cell": cell_key({**point.params, "seed": seed}), "point": point.label, "seed": seed,
                           "run": self.run_id, "log_dir": str((self.save_dir / f"trial_{trial.number}").resolve()),
                           "reuse_key": reuse_key(self.sweep, point, seed), "machine": this_machine()}.items():
            trial.set_user_attr(key, value)

    def _complete_trials(self, key: str):
        """(study name, trial) of every COMPLETE trial in the storage whose ``reuse_key`` is ``key``."""
        for summary in optuna.get_all_study_summaries(self.storage, include_best_trial=False):
            study_id = self.storage.get_study_id_from_name(summary.study_name)
            for done in self.storage.get_all_trials(study_id, deepcopy=False, states=(TrialState.COMPLETE,)):
                if done.user_attrs.get("reuse_key") == key:
                    yield summary.study_name, done

    def _completed_elsewhere(self, key: str) -> tuple[str, optuna.trial.FrozenTrial] | None:
        """A COMPLETE trial with this ``reuse_key`` that logged this sweep's objective, in any study of the
        storage (this one's own cells are never run twice anyway), with its study's name."""
        return next(((name, done) for name, done in self._complete_trials(key) if name != self.study.study_name
                     and any(self.sweep.metric in m for m in done.user_attrs.get("metrics", {}).values())), None)

    def _stage_donor(self, point: Point, seed: int, stage: str) -> tuple[Path, dict[str, float], list[str], str] | None:
        """A COMPLETE trial of any study that ran the point's first stage alone with its inputs, its
        encoder export on this machine: (its stage log directory, metrics, command, "<study> trial <n>")."""
        if point.stages[0] != stage or len(point.stages) == 1:  # a one-stage point: the whole trial is reused
            return None
        for name, done in self._complete_trials(stage_key(self.sweep, point, seed, stage)):
            log_dir = Path(done.user_attrs.get("log_dir", "")) / stage
            if stage in done.user_attrs.get("metrics", {}) and (log_dir / "checkpoints" / "encoder.pt").is_file():
                command = done.user_attrs.get("config", {}).get(stage, [])
                return log_dir, done.user_attrs["metrics"][stage], command, f"{name} trial {done.number}"
        return None

    def _cut_off(self, key: str) -> optuna.trial.FrozenTrial | None:
        """This study's latest trial with this ``reuse_key`` (the same stages, configs and seed) that a killed
        sweep left (failed as stale) with a fit's checkpoint on this machine: its fits go on from there."""
        for old in sorted(self.study.get_trials(deepcopy=False, states=(TrialState.FAIL,)), key=lambda t: -t.number):
            old_dir = Path(old.user_attrs.get("log_dir", ""))
            if (old.user_attrs.get("reuse_key") == key and old.user_attrs.get("error", "").startswith(STALE)
                    and any(cut_off_checkpoint(old_dir / stage / "checkpoints") for stage in FIT_STAGES)):
                return old
        return None

    def worker(self, name: str, threads: int | None = None) -> None:
        beat = self.storage.heartbeat_interval
        while self._take_budget():
            claim = self._claim()
            if claim == "done":
                self._give_back()
                return
            if claim == "wait":
                self._give_back()
                log.info("[%s] every free point is running in another worker; waiting", name)
                time.sleep(beat)
                continue
            self._run(name, *claim, threads=threads)

    def _run(self, name: str, trial: optuna.Trial, point: Point, seed: int, threads: int | None = None) -> None:
        trial_dir = self.save_dir / f"trial_{trial.number}"
        if trial_dir.exists():  # left by a deleted study of the same name
            shutil.rmtree(trial_dir)
        prefix = f"[{name}] trial {trial.number} {', '.join(f'{k}={v}' for k, v in point.params.items())} seed {seed}"
        stop = threading.Event()
        beats = threading.Thread(target=_heartbeat, args=(self.storage, trial._trial_id, stop), daemon=True)
        beats.start()
        start = time.time()
        value, metrics, commands = None, {}, {}
        info = {"metrics": metrics, "config": commands}
        try:
            key = self.storage.get_trial_user_attrs(trial._trial_id)["reuse_key"]  # set by _mark
            donor = self._completed_elsewhere(key)
            if donor is not None:
                study_name, done = donor
                metrics.update(done.user_attrs.get("metrics", {}))
                commands.update(done.user_attrs.get("config", {}))
                info.update(reused_from=f"{study_name} trial {done.number}", log_dir=done.user_attrs.get("log_dir", ""),
                            machine=done.user_attrs.get("machine"))  # where its numbers were computed
                log.info("%s: computed already by %s trial %d; recorded from it", prefix, study_name, done.number)
            else:
                if (cut_off := self._cut_off(key)) is not None:
                    old_dir = Path(cut_off.user_attrs["log_dir"])
                    fits = [stage for stage in FIT_STAGES if (old_dir / stage).is_dir()]
                    for stage in fits:  # copies: the failed trial keeps its files
                        shutil.copytree(old_dir / stage, trial_dir / stage)
                    info["resumed_from"] = f"trial {cut_off.number}"
                    log.info("%s: goes on from the checkpoints of trial %d, which a killed sweep cut off (%s)",
                             prefix, cut_off.number, ", ".join(fits))
                stage_donors = {}

                def reuse(stage: str) -> tuple[Path, dict[str, float], list[str]] | None:
                    donor = self._stage_donor(point, seed, stage)
                    if donor is None:
                        return None
                    *handed, stage_donors[stage] = donor
                    info["stage_reused_from"] = stage_donors
                    log.info("%s: %s computed already by %s; its encoder is used", prefix, stage, stage_donors[stage])
                    return tuple(handed)

                run_trial_stages(self.sweep, point, seed, save_dir=self.save_dir, trial=trial.number, trial_id=trial._trial_id,
                                 storage=self.storage_url, metrics=metrics, commands=commands,
                                 on_stage=lambda stage: log.info("%s: %s", prefix, stage), reuse=reuse, threads=threads)
            value = next((m[self.sweep.metric] for m in reversed(list(metrics.values())) if self.sweep.metric in m), None)
            if value is None:
                raise RuntimeError(f"no stage logged the objective {self.sweep.metric!r}; logged: "
                                   f"{sorted({k for m in metrics.values() for k in m})}")
            if not math.isfinite(value):  # Optuna refuses it, which would leave the trial RUNNING until it goes stale
                raise RuntimeError(f"the objective {self.sweep.metric!r} is {value}: e.g. a probe target that does not "
                                   "move in the held-out episodes has no R^2")
            state = TrialState.COMPLETE
            rollouts = metrics.get("evaluate", {})
            if "eval/episodes" in rollouts:  # pooled over seeds by the report (Wilson interval)
                info.update(successes=int(rollouts["eval/successes"]), episodes=int(rollouts["eval/episodes"]))
        except Exception as error:  # a failed trial is recorded and the study goes on
            value = None  # a failed or pruned trial has no value (Optuna refuses one)
            pruned = self.storage.get_trial_user_attrs(trial._trial_id).get("pruned_at_epoch")
            state = TrialState.PRUNED if isinstance(error, StageFailed) and pruned is not None else TrialState.FAIL
            info["error"] = f"pruned at epoch {pruned}" if state == TrialState.PRUNED else str(error)
        finally:
            stop.set()
        for key, item in info.items():
            trial.set_user_attr(key, item)
        try:
            self.study.tell(trial, value, state=state)
        except (optuna.exceptions.UpdateFinishedTrialError, ValueError) as error:
            log.warning("%s: could not record the result (%s)", prefix, error)
        self._count(trial.number, state, info.get("error"))
        trial_dir.mkdir(parents=True, exist_ok=True)
        (trial_dir / "trial.json").write_text(json.dumps(
            {"number": trial.number, "state": state.name, "value": value, "params": point.params, "seed": seed, **info}, indent=2))
        outcome = f"{self.sweep.metric} = {value:.4g}" if value is not None else info.get("error", "").splitlines()[0]
        log.info("%s: %s in %.0f s, %s", prefix, state.name, time.time() - start, outcome)


STALE = "stale:"  # how the error of a trial failed as stale begins
FIT_STAGES = ("pretrain", "finetune")  # the stages with checkpoints to go on from


def fail_stale_trials(study: optuna.Study, storage: optuna.storages.RDBStorage, run_id: str) -> list[int]:
    """``optuna.storages.fail_stale_trials``, with an ``error`` user attribute on each trial it fails;
    the numbers of those trials. Called under the claim lock, so no other worker fails them meanwhile."""
    silent = storage.grace_period or 2 * storage.heartbeat_interval
    error = (f"{STALE} no heartbeat for {silent} s, the sweep process running it was killed or lost; "
             f"failed by run {run_id}, which runs its cell again")
    failed = []
    for trial_id in storage._get_stale_trial_ids(study._study_id):  # what Optuna's own fail_stale_trials reads
        try:
            storage.set_trial_user_attr(trial_id, "error", error)  # first: a finished trial takes no attributes
            if storage.set_trial_state_values(trial_id, state=TrialState.FAIL):
                failed.append(storage.get_trial_number_from_id(trial_id))
        except optuna.exceptions.UpdateFinishedTrialError:  # it finished after all
            continue
    for number in failed:
        log.warning("trial %d was left running by a sweep that stopped: failed as stale, its cell runs again", number)
    return failed


def _suggest(trial: optuna.Trial, p: Param) -> object:
    """The param's value: a fixed (enqueued) grid value, or TPE's sample."""
    if p.choices is not None or p.values is not None:
        return trial.suggest_categorical(p.name, p.grid)
    if p.type == "int":
        return trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
    return trial.suggest_float(p.name, p.low, p.high, log=p.log)


def _heartbeat(storage: optuna.storages.RDBStorage, trial_id: int, stop: threading.Event) -> None:
    while not stop.wait(storage.heartbeat_interval):
        try:
            storage.record_heartbeat(trial_id)
        except Exception as error:  # a database hiccup must not kill the trial; the next beat retries
            log.warning("heartbeat of trial %d failed: %s", trial_id, error)


@functools.cache
def this_machine() -> dict:
    """What a trial's numbers depend on beyond its config (the report names the trials it sets apart): whether
    the CPU has bfloat16 instructions (the CPU presets' ``Bf16WhereSupported`` trains in bf16-mixed there, in
    float32 elsewhere), the GPU, torch's version."""
    import torch

    from lift3dvla.training.precision import cpu_bf16_support

    return {"cpu_bf16": cpu_bf16_support().native, "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def stage_threads(workers: int, cores: int | None = None) -> int | None:
    """Torch threads for each stage process while ``workers`` trials share this machine's ``cores``
    (default: ``usable_cores``): an equal share, at least one; None for one worker (torch's default,
    every core)."""
    if workers <= 1:
        return None
    return max(1, (cores or usable_cores()) // workers)


def run_sweep(run: Run, workers: int = 1) -> dict:
    """Run workers until the grid (or TPE budget, or ``max_trials``) is done; return state counts. With
    several workers each trial's stages get an equal share of the cores (``stage_threads``)."""
    share = stage_threads(workers)
    if share is not None:
        log.info("%d workers: each stage runs with OMP_NUM_THREADS=%s", workers, os.environ.get("OMP_NUM_THREADS", share))
    threads = [threading.Thread(target=run.worker, args=(f"w{i}", share), daemon=True) for i in range(1, workers)]
    for thread in threads:
        thread.start()
    run.worker("w0", share)
    for thread in threads:
        thread.join()
    return dict(run.counts)
