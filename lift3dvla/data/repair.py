"""Repair of a damaged demonstration store (``repair_store``): its damaged episodes recorded again
from their seeds, its intact ones kept.

A committed episode is damaged when one of its meta rows or one chunk holding its frames, in any
array, is missing or does not decode. The store is rebuilt as a copy under ``repairing_path``: intact
episodes are copied with their seeds, damaged ones recorded again from their recorded seeds, in the
original order, so the copy holds what an uninterrupted collection holds. The damaged store stays
untouched until the copy is whole; then it is renamed to ``replaced_path``, the copy to the store's
path, and the damaged store is deleted. A killed repair leaves the damaged store and a partial copy
(the next repair continues the copy), or the swap half done (finished by
``finish_interrupted_repair``, which collection and import call first, under the store's writer lock).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import zarr

from lift3dvla.data.store import (
    STATUS_COLLECTING,
    CorruptStoreError,
    DemoStore,
    NotAStoreError,
    StoreLayout,
    check_format,
    collection_command,
    stored_chunk_rows,
    writer_lock,
)

log = logging.getLogger(__name__)


def repairing_path(path: str | os.PathLike) -> Path:
    """Where ``repair_store`` builds the repaired copy of ``path``: ``.<task>.zarr.repairing``."""
    path = Path(path)
    return path.with_name(f".{path.name}.repairing")


def replaced_path(path: str | os.PathLike) -> Path:
    """Where ``repair_store`` sets the damaged store aside while its copy takes ``path``: ``.<task>.zarr.replaced``."""
    path = Path(path)
    return path.with_name(f".{path.name}.replaced")


# creating_path, repairing_path, replaced_path, the creating_path of a repairing_path, and lock_path
_LEFTOVER_SUFFIXES = (".zarr.creating", ".zarr.repairing", ".zarr.replaced", ".zarr.repairing.creating", ".zarr.lock")


def is_leftover(path: str | os.PathLike) -> bool:
    """Whether ``path`` is what a killed ``DemoStore.create`` or ``repair_store`` leaves, or a store's
    writer lock file (``lock_path``)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(_LEFTOVER_SUFFIXES)


class Recording(NamedTuple):
    """One episode recorded again for ``repair_store``."""

    frames: dict[str, np.ndarray]  # data array name -> (T, ...), as for ``append_episode``
    seed: int
    success_step: int
    failed: int  # attempts before it that failed (their seeds skipped)


# record(first_seed, last_seed) -> the first successful episode among those seeds, in order, or None
Recorder = Callable[[int, int], Recording | None]


@dataclass(frozen=True)
class RepairReport:
    """What ``repair_store`` did, over the committed episodes it found."""

    intact_seeds: tuple[int, ...]  # episodes kept as they were
    recorded_seeds: tuple[int, ...]  # damaged episodes, recorded again
    rejected: int = 0  # failed attempts of this run: only where a lost seed was searched for
    frames: int = 0  # frames of the episodes recorded again in this run


@dataclass(frozen=True)
class Damage:
    """A store's committed episodes as ``inspect_damage`` reads them: per episode its recorded seed,
    frame span and success step (None where lost), and which episodes lost anything."""

    path: Path
    attrs: dict[str, Any]
    seeds: tuple[int | None, ...]
    spans: tuple[tuple[int, int] | None, ...]  # frames [start, end)
    success_steps: tuple[int | None, ...]
    damaged: tuple[int, ...]  # a meta row lost, or a chunk of its frames missing or unreadable in any array

    @property
    def episodes(self) -> int:
        return len(self.seeds)

    @property
    def intact(self) -> tuple[int, ...]:
        return tuple(sorted(set(range(self.episodes)) - set(self.damaged)))

    @property
    def layout(self) -> StoreLayout:
        return StoreLayout(**self.attrs["layout"])


def read_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """A store's root attributes, read without checking its arrays (so also of a store too damaged to
    open). NotAStoreError, IncompatibleStoreError, or CorruptStoreError where they cannot be read: such
    a store cannot be repaired."""
    path = Path(path)
    if not (path / ".zgroup").is_file():
        raise NotAStoreError(f"{path} is not a zarr store (no .zgroup); collect one with `lift3dvla collect`")
    try:
        attrs = zarr.open_group(str(path), mode="r").attrs.asdict()
    except Exception as error:  # an unreadable attribute file or group
        raise CorruptStoreError(f"{path}: cannot read the store's metadata ({error}), so it cannot be repaired; delete it and re-collect the task") from error
    check_format(path, attrs)
    missing = [key for key in ("layout", "num_episodes", "attempts", "collection") if key not in attrs]
    if "layout" in attrs:
        try:
            StoreLayout(**attrs["layout"])
        except TypeError:  # not a mapping of StoreLayout's fields
            missing.append("a valid layout")
    if missing:
        raise CorruptStoreError(
            f"{path}: the store's metadata lacks {', '.join(missing)}, so it cannot be repaired; delete it and "
            f"collect again with: {collection_command(attrs)}"
        )
    return attrs


def inspect_damage(path: str | os.PathLike) -> Damage:
    """Which committed episodes of the store at ``path`` are intact and which damaged (reads every chunk
    that holds committed frames once, to find those that do not decode)."""
    path = Path(path)
    attrs = read_attrs(path)
    group = zarr.open_group(str(path), mode="r")
    episodes = int(attrs["num_episodes"])
    ends, ends_read = _meta_column(group, path, "episode_ends", episodes)
    seeds, seeds_read = _meta_column(group, path, "episode_seed", episodes)
    steps, steps_read = _meta_column(group, path, "success_step", episodes)
    if np.any(np.diff(seeds[seeds_read]) < 1):
        raise CorruptStoreError(
            f"{path}: meta/episode_seed is not increasing, so the episodes' seeds are unknown and it cannot be "
            f"repaired; delete it and collect again with: {collection_command(attrs)}"
        )
    spans = _episode_spans(ends, ends_read)
    frames = max((span[1] for span in spans if span), default=0)
    data = [
        _readable_rows(group, f"data/{name}", path, frames, frame_shape)
        for name, (frame_shape, _, _, _) in StoreLayout(**attrs["layout"]).arrays().items()
    ]
    damaged = tuple(
        episode
        for episode, span in enumerate(spans)
        if not (seeds_read[episode] and steps_read[episode] and span and all(_holds(array, rows, span) for array, rows in data))
    )
    return Damage(
        path,
        attrs,
        tuple(int(seed) if read else None for seed, read in zip(seeds, seeds_read)),
        tuple(spans),
        tuple(int(step) if read else None for step, read in zip(steps, steps_read)),
        damaged,
    )


def _readable_rows(
    group: zarr.Group, name: str, root: Path, length: int, frame_shape: tuple[int, ...] | None = None
) -> tuple[zarr.Array | None, set[int]]:
    """The array ``name`` and the indices along T of its chunks among the first ``length`` frames that
    are on disk and decode; (None, set()) where its metadata is lost or its frames are not ``frame_shape``."""
    try:
        array = group[name]
    except Exception:  # its .zarray is missing or unreadable
        return None, set()
    if frame_shape is not None and tuple(array.shape[1:]) != frame_shape:
        return None, set()
    per_chunk, readable = array.chunks[0], set()
    for row in stored_chunk_rows(array, root):
        if row * per_chunk >= min(length, array.shape[0]):
            continue
        try:
            array[row * per_chunk : (row + 1) * per_chunk]
        except Exception:  # a truncated or overwritten chunk file (blosc, or zarr, refuses it)
            continue
        readable.add(row)
    return array, readable


def _holds(array: zarr.Array | None, readable: set[int], span: tuple[int, int]) -> bool:
    """Whether every chunk holding frames [start, end) of ``array`` is readable."""
    start, end = span
    if array is None or end > array.shape[0]:
        return False
    per_chunk = array.chunks[0]
    return all(row in readable for row in range(start // per_chunk, math.ceil(end / per_chunk)))


def _meta_column(group: zarr.Group, root: Path, name: str, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(E,) int64 entries of ``meta/<name>`` and (E,) bool: whether each could be read."""
    values, read = np.zeros(episodes, np.int64), np.zeros(episodes, bool)
    array, rows = _readable_rows(group, f"meta/{name}", root, episodes)
    for row in rows:
        span = slice(row * array.chunks[0], min((row + 1) * array.chunks[0], episodes, array.shape[0]))
        values[span], read[span] = array[span], True
    return values, read


def _episode_spans(ends: np.ndarray, read: np.ndarray) -> list[tuple[int, int] | None]:
    """Frames [start, end) of each episode whose bounding ends were read and lie past every earlier end
    read; None for the others (lost or contradictory metadata: their frames cannot be located)."""
    spans: list[tuple[int, int] | None] = []
    start, start_read, furthest = 0, True, 0
    for end, end_read in zip(ends.tolist(), read.tolist()):
        spans.append((start, end) if start_read and end_read and furthest <= start < end else None)
        if end_read:
            furthest = max(furthest, end)
        start, start_read = end, end_read
    return spans


def _repair_copy(path: Path, damage: Damage) -> DemoStore:
    """The repaired copy of ``path``, opened for appending: the one a killed repair left, if its
    episodes are a prefix of the repaired store, else a new, empty one with the store's attributes."""
    copy_path = repairing_path(path)
    if copy_path.exists():
        try:
            copy = DemoStore.open(copy_path, mode="r+")
        except Exception:  # a copy that cannot be continued is built again: it holds nothing of its own
            copy = None
        if copy is not None and _continues(copy, damage):
            log.info("%s: continuing the repaired copy %s from episode %d", path, copy_path, copy.num_episodes)
            return copy
        shutil.rmtree(copy_path)
    own = ("format", "format_version", "layout", "num_episodes", "status")  # DemoStore.create sets these
    return DemoStore.create(copy_path, damage.layout, {key: value for key, value in damage.attrs.items() if key not in own})


def _continues(copy: DemoStore, damage: Damage) -> bool:
    """Whether ``copy`` holds a prefix of the repaired store: the same layout and settings, and seeds
    that agree with every recorded one."""
    settings = damage.attrs["collection"].get("settings")
    seeds = copy.episode_seeds.tolist()
    return (
        copy.layout == damage.layout
        and copy.attrs.get("collection", {}).get("settings") == settings
        and len(seeds) <= damage.episodes
        and all(recorded is None or recorded == seed for recorded, seed in zip(damage.seeds, seeds))
    )


def _fill_repair_copy(copy: DemoStore, damage: Damage, record: Recorder) -> tuple[int, int]:
    """Append the store's episodes from ``copy.num_episodes`` on: intact ones read from the store,
    damaged ones recorded again. Returns (failed attempts, frames recorded)."""
    source = zarr.open_group(str(damage.path), mode="r")
    first_seed = int(damage.attrs["collection"].get("settings", {}).get("seed", 0))
    # Seeds first_seed .. end_seed - 1 were used, kept or rejected: a lost seed lies among them.
    end_seed = first_seed + int(damage.attrs["attempts"])
    damaged, rejected, frames = set(damage.damaged), 0, 0
    for episode in range(copy.num_episodes, damage.episodes):
        seed = damage.seeds[episode]
        if episode not in damaged:
            start, end = damage.spans[episode]
            episode_frames = {name: source[f"data/{name}"][start:end] for name in copy.array_names}
            copy.append_episode(episode_frames, seed, damage.success_steps[episode])
            continue
        if seed is None:  # between the previous episode's seed and the next recorded one
            first = int(copy.episode_seeds[-1]) + 1 if copy.num_episodes else first_seed
            last = next((s for s in damage.seeds[episode + 1 :] if s is not None), end_seed) - 1
        else:
            first = last = seed
        recording = record(first, last)
        if recording is None:
            raise CorruptStoreError(
                f"{damage.path}: episode {episode} cannot be recorded again: no seed in {first}..{last} succeeds now "
                f"(recorded with {damage.attrs.get('versions', {})}); delete the store and collect again with: {collection_command(damage.attrs)}"
            )
        if damage.success_steps[episode] not in (None, recording.success_step):
            log.warning(
                "%s: episode %d (seed %d) recorded again reaches success at step %d, the store recorded %d: the "
                "simulator differs from the one that recorded the store (%s)", damage.path, episode, recording.seed,
                recording.success_step, damage.success_steps[episode], damage.attrs.get("versions", {}),
            )
        copy.append_episode(recording.frames, recording.seed, recording.success_step)
        rejected += recording.failed
        frames += len(next(iter(recording.frames.values())))
    last_used = int(copy.episode_seeds[-1]) - first_seed + 1 if copy.num_episodes else 0
    copy.update_attrs(attempts=max(int(damage.attrs["attempts"]), last_used), status=damage.attrs.get("status", STATUS_COLLECTING))
    return rejected, frames


def _swap_in(copy_path: Path, path: Path) -> None:
    """Put the whole repaired copy at ``path`` and delete the damaged store (module docstring)."""
    replaced = replaced_path(path)
    os.replace(path, replaced)  # until the next rename, finish_interrupted_repair completes the swap
    os.replace(copy_path, path)
    shutil.rmtree(replaced)


def finish_interrupted_repair(path: str | os.PathLike) -> None:
    """Complete the swap of a ``repair_store`` killed while putting its copy in place: the copy is
    whole by then, so it takes ``path``; then the damaged store set aside is deleted. Under the
    store's writer lock: a repair still swapping is not finished by someone else (StoreBusyError)."""
    path = Path(path)
    if replaced_path(path).exists():
        with writer_lock(path):
            _finish_swap(path)


def _finish_swap(path: Path) -> None:
    """``finish_interrupted_repair``'s work, by a caller that holds the writer lock."""
    replaced = replaced_path(path)
    if not replaced.exists():  # finished meanwhile by whoever held the lock
        return
    if not path.exists():  # killed between the two renames of _swap_in
        copy = repairing_path(path)
        # Without a copy (removed by hand) the damaged store goes back: nothing is lost either way.
        os.replace(copy if copy.exists() else replaced, path)
        log.warning("%s: finished a repair that was interrupted while swapping in the repaired copy", path)
    if replaced.exists():
        shutil.rmtree(replaced)


def repair_store(path: str | os.PathLike, record: Recorder) -> tuple[DemoStore, RepairReport]:
    """Rebuild a damaged store as an uninterrupted collection writes it, and open it for appending.

    Intact episodes are copied with their seeds; each damaged one is recorded again by
    ``record(seed, seed)`` from its recorded seed (where the seed itself was lost: the first
    success among the seeds between its neighbours'), in the original order. An undamaged store is
    only opened. The copy is swapped in once whole (module docstring), so a kill loses nothing
    intact. CorruptStoreError, naming ``path``, where the store cannot be repaired. The caller holds
    the store's writer lock (``writer_lock``).
    """
    path = Path(path)
    _finish_swap(path)  # the caller holds the writer lock (collect_task, the importer's _write_remaining)
    damage = inspect_damage(path)
    if not damage.damaged:
        log.info("%s: no committed episode is damaged; nothing to repair", path)
        store = DemoStore.open(path, mode="r+")
        return store, RepairReport(intact_seeds=tuple(store.episode_seeds.tolist()), recorded_seeds=())
    log.warning(
        "%s: %d of %d committed episodes are damaged (episodes %s): recording them again from their seeds, "
        "keeping the %d intact ones", path, len(damage.damaged), damage.episodes, list(damage.damaged), len(damage.intact),
    )
    copy = _repair_copy(path, damage)
    rejected, frames = _fill_repair_copy(copy, damage, record)
    _swap_in(copy.path, path)
    store = DemoStore.open(path, mode="r+")
    seeds = store.episode_seeds.tolist()
    report = RepairReport(tuple(seeds[i] for i in damage.intact), tuple(seeds[i] for i in damage.damaged), rejected, frames)
    return store, report
