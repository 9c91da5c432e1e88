"""Resumable collection of scripted MetaWorld demonstrations into one store per task.

Seeds: attempt k of a task resets with seed ``config.seed + k`` (k = 0, 1, ...), well below
``EVAL_SEED_OFFSET``, where evaluation seeds start. Rejected attempts use up their seed, so a store's
episodes and seeds depend only on the config, also across interruptions and reruns.

Resuming: every attempt updates the store's ``attempts`` attribute (with the commit, for kept
episodes), so rerunning the same command continues with the next seed and stops at exactly the
requested count. Repairing (``repair=True``): the damaged episodes are recorded again from their
recorded seeds and the intact ones kept (``lift3dvla.data.repair``), so a repaired store holds what an
uninterrupted collection holds. Each task's store is written by one process only; ``workers`` > 1
runs tasks in separate (spawned) processes.
"""

from __future__ import annotations

import math
import platform
import shlex
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from importlib import metadata
from pathlib import Path
from typing import Callable

import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo loads)
from lift3dvla.data.repair import Recorder, Recording, RepairReport, finish_interrupted_repair, is_leftover, read_attrs, repair_store
from lift3dvla.data.store import (
    STATUS_COLLECTING,
    STATUS_COMPLETE,
    STATUS_SHORT,
    CorruptStoreError,
    DemoStore,
    IncompatibleStoreError,
    StoreLayout,
    is_demo_store,
    store_path,
    writer_lock,
)
from lift3dvla.data.workers import BackgroundWriter, run_in_processes
from lift3dvla.envs.metaworld_env import ACTION_DIM, ENV_STATE_DIM, STATE_DIM, MetaWorldPointCloudEnv, camera_names
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX, check_crop_box
from lift3dvla.envs.scripted import Policy, record_demonstration, scripted_policy
from lift3dvla.envs.tasks import instruction, resolve_tasks

# (task, kept, rejected, frames recorded in this run, seconds in this run)
ProgressFn = Callable[[str, int, int, int, float], None]

_VERSIONED_PACKAGES = ("lift3dvla", "metaworld", "mujoco", "gymnasium", "zarr", "numcodecs", "numpy", "torch", "numba")


class ConfigError(ValueError):
    """A collection setting out of range; ``field`` names it (the CLI turns it into its flag)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field} {message}")
        self.field, self.message = field, message


def check_crop_setting(crop_min, crop_max) -> None:
    """The crop box of a collection or import setting, refused as the ``crop_min`` field."""
    try:
        check_crop_box(crop_min, crop_max)
    except ValueError as error:
        raise ConfigError("crop_min", f"must be below crop_max on every axis ({error})") from error


@dataclass(frozen=True)
class CollectConfig:
    """Everything that decides a collection's result (``episodes`` and ``workers`` aside, which a rerun
    may change: a larger ``episodes`` extends the stores)."""

    tasks: tuple[str, ...]
    episodes: int
    out: str
    seed: int = 0
    rgb: bool = True
    point_colors: bool = False
    camera: str = "corner"
    image_size: int = 224
    num_points: int = 1024
    crop_min: tuple[float, float, float] = DEFAULT_CROP_BOX[0]
    crop_max: tuple[float, float, float] = DEFAULT_CROP_BOX[1]
    max_steps: int = 200
    success_hold: int = 5
    attempts_per_episode: float = 5.0
    workers: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(resolve_tasks(list(self.tasks))))
        object.__setattr__(self, "crop_min", tuple(map(float, self.crop_min)))
        object.__setattr__(self, "crop_max", tuple(map(float, self.crop_max)))
        try:
            object.__setattr__(self, "camera", ",".join(camera_names(self.camera)))
        except ValueError as error:
            raise ConfigError("camera", str(error).removeprefix("camera ")) from error
        for name in ("episodes", "workers", "image_size", "num_points", "max_steps", "success_hold", "attempts_per_episode"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise ConfigError("seed", f"must be >= 0, got {self.seed}")
        check_crop_setting(self.crop_min, self.crop_max)

    @property
    def max_attempts(self) -> int:
        """Attempts (seeds) a task may use in all, kept and rejected together."""
        return math.ceil(self.attempts_per_episode * self.episodes)

    def settings(self) -> dict:
        """The fields a resumed store must have been collected with."""
        keys = ("seed", "rgb", "point_colors", "camera", "image_size", "num_points", "crop_min", "crop_max", "max_steps", "success_hold")
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items() if key in keys}

    def env_kwargs(self) -> dict:
        return {
            "camera": self.camera,
            "image_size": self.image_size,
            "num_points": self.num_points,
            "crop_min": self.crop_min,
            "crop_max": self.crop_max,
            "rgb": self.rgb,
            "point_colors": self.point_colors,
            "max_steps": self.max_steps,
        }

    def layout(self) -> StoreLayout:
        return StoreLayout(self.num_points, self.image_size, self.rgb, self.point_colors, STATE_DIM, ACTION_DIM, ENV_STATE_DIM)

    def command(self, task: str | None = None) -> str:
        """The CLI command that reproduces (and resumes) this collection, for one task or all."""
        tasks = task or ",".join(self.tasks)
        parts = ["lift3dvla", "collect", "--tasks", tasks, "--episodes", str(self.episodes), "--out", self.out, "--seed", str(self.seed)]
        parts.append("--rgb" if self.rgb else "--no-rgb")
        if self.point_colors:
            parts.append("--point-colors")
        defaults = CollectConfig(tasks=("reach",), episodes=1, out=".")
        for name in ("camera", "image_size", "num_points", "crop_min", "crop_max", "max_steps", "success_hold", "attempts_per_episode"):
            value = getattr(self, name)
            if value != getattr(defaults, name):
                text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
                parts += [f"--{name.replace('_', '-')}", text]
        return shlex.join(parts)


@dataclass
class TaskReport:
    """How one task's collection went. kept / attempts count the whole store, frames / seconds this run;
    ``repair`` says what a repair kept and recorded again."""

    task: str
    requested: int
    kept: int
    attempts: int
    frames: int = 0
    seconds: float = 0.0
    path: str = ""
    notes: list[str] = field(default_factory=list)
    repair: RepairReport | None = None

    @property
    def rejected(self) -> int:
        return self.attempts - self.kept

    @property
    def short_by(self) -> int:
        return max(0, self.requested - self.kept)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def check_output_dir(config: CollectConfig, repair: bool = False) -> None:
    """Fail before any work if ``out`` holds anything but our stores, or a store of this run cannot be
    resumed with this config (other settings, corrupt without ``repair``, another format version)."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a directory; choose another output path")
    if out.is_dir():
        foreign = sorted(
            entry.name
            for entry in out.iterdir()
            if not (entry.name.endswith(".zarr") and is_demo_store(entry))
            and not is_leftover(entry)
        )
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise FileExistsError(
                f"--out {out} holds entries that are not lift3dvla demonstration stores ({shown}); "
                "nothing was changed. Choose an empty or new directory, or one of earlier collections"
            )
    for task in config.tasks:
        path = store_path(out, task)
        if not path.exists():
            continue
        try:
            attrs = DemoStore.open(path, allow_incomplete=True).attrs
        except CorruptStoreError:
            if not repair:
                raise
            attrs = read_attrs(path)  # all a repair needs; a store whose attributes are lost cannot be repaired
        stored = attrs.get("collection", {}).get("settings", {})
        changed = {key: (stored.get(key), value) for key, value in config.settings().items() if stored.get(key) != value}
        if changed:
            detail = "; ".join(f"{key}: store has {old!r}, asked for {new!r}" for key, (old, new) in changed.items())
            raise IncompatibleStoreError(
                f"{path} was collected with other settings ({detail}). Rerun with the store's settings to resume "
                f"({attrs['collection']['command']}), or use another --out"
            )


def camera_attrs(name: str, image_size: int, cameras: list[dict]) -> dict:
    """A store's ``camera`` and ``cameras`` attributes. ``camera`` is the primary camera (the first of
    ``cameras``): its intrinsics and pose (MuJoCo / OpenGL convention) are what datasets hand the lifted
    encoder for its camera-aligned front face, in the keys a single-camera store has always had; ``name``
    is the whole comma list, so rollouts rebuild the same fused observation. ``cameras`` holds every
    camera's parameters (name, height, width, intrinsics, camera_to_world)."""
    primary = cameras[0]
    return {
        "camera": {
            "name": name,
            "image_size": image_size,
            "intrinsics": primary["intrinsics"],
            "camera_to_world": primary["camera_to_world"],
            "primary": primary["name"],
        },
        "cameras": cameras,
    }


def _store_attrs(config: CollectConfig, task: str, env: MetaWorldPointCloudEnv) -> dict:
    return {
        "task": task,
        "instruction": instruction(task),
        **camera_attrs(config.camera, config.image_size, env.camera_parameters()),
        "crop_box": {"min": list(config.crop_min), "max": list(config.crop_max), "frame": "world"},
        "num_points": config.num_points,
        "rgb": config.rgb,
        "point_colors": config.point_colors,
        "max_steps": config.max_steps,
        "success_hold": config.success_hold,
        "versions": package_versions(),
        "collection": {
            "settings": config.settings(),
            "episodes": config.episodes,
            "max_attempts": config.max_attempts,
            "command": config.command(task),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
        "attempts": 0,
    }


def collect_task(config: CollectConfig, task: str, progress: ProgressFn | None = None, *, repair: bool = False) -> TaskReport:
    """Collect (or resume) one task's store until it holds ``config.episodes`` episodes or the
    attempt limit is reached. A store this run would not change is only read: a rerun of a finished
    collection writes nothing, so it is safe while other processes train on the store."""
    path = store_path(config.out, task)
    if not repair and (finished := _finished_report(config, task, path)):
        return finished
    with writer_lock(path):
        env = MetaWorldPointCloudEnv(task, **config.env_kwargs())
        start = time.perf_counter()
        try:
            # A first reset checks the crop box keeps points and gives the camera poses for the metadata.
            env.reset(seed=config.seed)
            record = partial(_record_first_success, env, scripted_policy(task), config.success_hold) if repair else None
            store, repaired = open_task_store(
                path,
                config.layout(),
                partial(_store_attrs, config, task, env),
                {"episodes": config.episodes, "max_attempts": config.max_attempts, "command": config.command(task)},
                record,
            )
            report = _collect_episodes(config, task, env, store, progress)
        finally:
            env.close()
    add_repair_note(report, repaired, start)
    return report


def _finished_report(config: CollectConfig, task: str, path: Path) -> TaskReport | None:
    """The report of a store that collecting would leave as it is (its collection finished with the
    status this request would give it, and no episode is left to try for), or None."""
    if not path.exists():
        return None
    store = DemoStore.open(path, allow_incomplete=True)
    attempts = int(store.attrs["attempts"])
    nothing_to_try = store.num_episodes >= config.episodes or attempts >= config.max_attempts
    if store.status != _final_status(store.num_episodes, config) or not nothing_to_try:
        return None
    return _task_report(config, task, store, attempts, frames=0, seconds=0.0)


def _final_status(kept: int, config: CollectConfig) -> str:
    """The status a collection that stopped with ``kept`` episodes leaves its store in."""
    return STATUS_COMPLETE if kept >= config.episodes else STATUS_SHORT


def _task_report(config: CollectConfig, task: str, store: DemoStore, attempts: int, frames: int, seconds: float) -> TaskReport:
    report = TaskReport(task, config.episodes, store.num_episodes, attempts, frames, seconds, str(store.path))
    if report.short_by:
        report.notes.append(f"retry limit reached: {attempts} attempts (seeds {config.seed}..{config.seed + attempts - 1})")
    return report


def open_task_store(
    path: Path, layout: StoreLayout, attrs: Callable[[], dict], collection: dict, repair_with: Recorder | None = None
) -> tuple[DemoStore, RepairReport | None]:
    """Open a task's store to append to it: resume an existing one (``DemoStore.open(mode="r+")`` drops
    an uncommitted tail), repair a damaged one with ``repair_with`` (``lift3dvla.data.repair``), or
    create it with ``attrs()``. ``collection`` (requested episodes, retry limit, the command that
    resumes it) updates its ``collection`` attribute, and the store is marked unfinished until the
    caller sets its final status, so an interrupted extension of a complete store is caught.
    ``collect`` and ``import`` both write their stores through this."""
    repaired = None
    if path.exists() and repair_with is not None:
        store, repaired = repair_store(path, repair_with)
    elif path.exists():
        store = DemoStore.open(path, mode="r+")
    else:
        store = DemoStore.create(path, layout, attrs())
    store.update_attrs(status=STATUS_COLLECTING, collection={**store.attrs["collection"], **collection})
    return store, repaired


def add_repair_note(report: TaskReport, repaired: RepairReport | None, start: float) -> None:
    """Count a repair's frames and time into ``report`` and say what it kept and recorded again."""
    if repaired is None:
        return
    report.repair, report.frames, report.seconds = repaired, report.frames + repaired.frames, time.perf_counter() - start
    report.notes.append(
        f"repaired: kept {len(repaired.intact_seeds)} intact episodes, recorded {len(repaired.recorded_seeds)} again "
        f"(seeds {list(repaired.recorded_seeds)}), {repaired.rejected} failed attempts while repairing"
    )


def _record_first_success(env: MetaWorldPointCloudEnv, policy: Policy, success_hold: int, first: int, last: int) -> Recording | None:
    """The first successful demonstration among seeds ``first`` .. ``last``, in order (a repair's
    ``Recorder``); None when all fail."""
    for seed in range(first, last + 1):
        demo = record_demonstration(env, policy, seed=seed, success_hold=success_hold)
        if demo.success:
            return Recording(demo.frames, seed, demo.success_step, failed=seed - first)
    return None


def _collect_episodes(config: CollectConfig, task: str, env: MetaWorldPointCloudEnv, store: DemoStore, progress: ProgressFn | None) -> TaskReport:
    policy = scripted_policy(task)
    kept, attempts, frames, start = store.num_episodes, int(store.attrs["attempts"]), 0, time.perf_counter()
    if progress:
        progress(task, kept, attempts - kept, 0, 0.0)
    writer = BackgroundWriter()
    try:
        while kept < config.episodes and attempts < config.max_attempts:
            demo = record_demonstration(env, policy, seed=config.seed + attempts, success_hold=config.success_hold)
            attempts += 1
            frames += demo.length
            if demo.success:
                kept += 1
                writer.submit(store.append_episode, demo.frames, demo.seed, demo.success_step, attempts=attempts)
            else:
                writer.submit(store.update_attrs, attempts=attempts)
            if progress:
                progress(task, kept, attempts - kept, frames, time.perf_counter() - start)
        writer.submit(store.update_attrs, status=_final_status(kept, config))
    finally:
        writer.close()
    return _task_report(config, task, store, attempts, frames, time.perf_counter() - start)


def collect(config: CollectConfig, progress: ProgressFn | None = None, repair: bool = False) -> list[TaskReport]:
    """Collect every task of ``config``; checks the output directory first. Returns one report per task."""
    for task in config.tasks:  # a repair killed while swapping in its (whole) copy: finish it before anything looks
        finish_interrupted_repair(store_path(config.out, task))
    check_output_dir(config, repair)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    job = partial(collect_task, config, repair=repair)
    if config.workers == 1 or len(config.tasks) == 1:
        return [job(task, progress) for task in config.tasks]
    return run_in_processes(job, list(config.tasks), config.workers, progress)
