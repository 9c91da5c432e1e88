"""One task's demonstrations in one zarr store, in the layout of 3D Diffusion Policy and Lift3D.

    <out>/<task>.zarr/
        data/point_cloud   (T, N, 3)    float32  world frame, cropped, FPS
        data/rgb           (T, H, W, 3) uint8    only when collected with RGB
        data/point_rgb     (T, N, 3)    uint8    only with per-point colours
        data/state         (T, S)       float32  end-effector xyz + gripper opening
        data/action        (T, A)       float32  action taken at that frame
        data/crop_count    (T,)         int32    points inside the crop box before sampling
                                                 (< N: points were repeated to reach N)
        meta/episode_ends  (E,)         int64    cumulative frame counts (DP3 convention)
        meta/episode_seed  (E,)         int64    reset seed of each episode
        meta/success_step  (E,)         int64    first frame of the final success run, per episode
        .zattrs            task, instruction, camera, crop box, versions, collection config, commit

Written as zarr format 2 (zarr 3 writes it; DP3's and Lift3D's zarr 2 readers open it). Frames are
chunked a few at a time along T, so readers touch only the chunks they need.

Commit protocol (kill-safety): an episode's frames are appended to the data arrays, then its meta
rows, and only then is ``num_episodes`` in the root attributes raised. That attribute file is
replaced atomically (zarr's local store writes through a temporary file and a rename), so a killed
writer leaves at worst an uncommitted tail beyond the last committed episode: readers never see it,
and reopening for writing truncates it.

Damaged committed episodes are recorded again by ``lift3dvla.data.repair``.
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import re
import shutil
import socket
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import numcodecs
import numpy as np
import zarr

log = logging.getLogger(__name__)

FORMAT_NAME = "lift3dvla-demos"
FORMAT_VERSION = 1

STATUS_COLLECTING = "collecting"  # collection started and has not finished (or was interrupted)
STATUS_COMPLETE = "complete"  # holds the requested number of episodes
STATUS_SHORT = "short"  # the retry limit was reached first; usable, with fewer episodes

_FLOAT_CODEC = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
_IMAGE_CODEC = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
# Frames per chunk: about 100-600 kB raw, so a random frame read decompresses little.
_CLOUD_CHUNK, _IMAGE_CHUNK, _VECTOR_CHUNK, _META_CHUNK = 8, 4, 1024, 4096
_CHUNK_NAME = re.compile(r"^(\d+)(\.0)*$")

META_ARRAYS = ("episode_ends", "episode_seed", "success_step")


class StoreError(Exception):
    """Base class of the store's errors; each message says how to repair or resume."""


class NotAStoreError(StoreError):
    """The path holds nothing, or something that is not a lift3dvla demonstration store."""


class IncompatibleStoreError(StoreError):
    """A store of another format version, or collected with other settings than asked for."""


class CorruptStoreError(StoreError):
    """Committed episodes are damaged (missing chunks, short arrays, bad metadata)."""


class IncompleteStoreError(StoreError):
    """Collection started but has not finished."""


class StoreBusyError(StoreError):
    """Another process is writing the store (a collection, import or repair running now)."""


@dataclass(frozen=True)
class StoreLayout:
    """What one frame holds: sets the data arrays' shapes."""

    num_points: int
    image_size: int
    rgb: bool
    point_colors: bool
    state_dim: int = 4
    action_dim: int = 4
    # The simulator's full observation vector per frame (MetaWorld: 39-D), for feature probes; 0 in
    # stores collected before it was recorded, which stay readable.
    env_state_dim: int = 0

    def arrays(self) -> dict[str, tuple[tuple[int, ...], str, int, Any]]:
        """name -> (frame shape, dtype, frames per chunk, codec) of every data array."""
        specs: dict[str, tuple[tuple[int, ...], str, int, Any]] = {
            "point_cloud": ((self.num_points, 3), "float32", _CLOUD_CHUNK, _FLOAT_CODEC),
            "state": ((self.state_dim,), "float32", _VECTOR_CHUNK, _FLOAT_CODEC),
            "action": ((self.action_dim,), "float32", _VECTOR_CHUNK, _FLOAT_CODEC),
            "crop_count": ((), "int32", _VECTOR_CHUNK, _FLOAT_CODEC),
        }
        if self.env_state_dim:
            specs["env_state"] = ((self.env_state_dim,), "float32", _VECTOR_CHUNK, _FLOAT_CODEC)
        if self.rgb:
            specs["rgb"] = ((self.image_size, self.image_size, 3), "uint8", _IMAGE_CHUNK, _IMAGE_CODEC)
        if self.point_colors:
            specs["point_rgb"] = ((self.num_points, 3), "uint8", _CLOUD_CHUNK, _IMAGE_CODEC)
        return specs


def store_path(out: str | os.PathLike, task: str) -> Path:
    """Where a task's store lives: ``<out>/<task>.zarr``."""
    return Path(out) / f"{task}.zarr"


def lock_path(path: str | os.PathLike) -> Path:
    """The writer lock file of the store at ``path``: ``.<task>.zarr.lock`` beside it (kept, never deleted:
    removing a lock file while another process waits on it would let two writers in)."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


@contextmanager
def writer_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold the one-writer lock of the store at ``path`` while the block writes it; StoreBusyError at
    once if another process holds it. Two writers would drop each other's temporary files and tails
    (``truncate_uncommitted``); readers take no lock (they see only committed episodes)."""
    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise StoreBusyError(
                f"{path} is being written by {holder} (a collection, import or repair); nothing was changed. "
                "Wait for it to finish, or stop it, and rerun"
            ) from None
        handle.truncate(0)
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}")
        handle.flush()
        yield  # closing the file releases the lock, also when the process is killed


def creating_path(path: str | os.PathLike) -> Path:
    """Where ``DemoStore.create`` builds a store before renaming it to ``path``: ``.<task>.zarr.creating``."""
    path = Path(path)
    return path.with_name(f".{path.name}.creating")


def is_demo_store(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like one of our stores (a zarr group whose attributes name our format)."""
    try:
        return zarr.open_group(str(path), mode="r").attrs.get("format") == FORMAT_NAME
    except Exception:  # anything unreadable is not ours
        return False


def _complete_chunks(array: zarr.Array) -> zarr.Array:
    """The array with every chunk written, even one that holds only the fill value (zarr skips those
    by default): a missing chunk then always means lost data, which validation can detect."""
    return array.with_config({"write_empty_chunks": True})


def stored_chunk_rows(array: zarr.Array, root: Path) -> set[int]:
    """Indices along T of the chunks present on disk (zarr v2 keys ``i.0.0``); temporary files of an
    interrupted write are not chunks."""
    folder = root / array.path
    if not folder.is_dir():
        return set()
    return {int(m.group(1)) for name in os.listdir(folder) if (m := _CHUNK_NAME.match(name))}


def _intact_frames(array: zarr.Array, root: Path, length: int) -> int:
    """How many leading frames of ``array`` (up to ``length``) have every chunk on disk."""
    rows, per_chunk = stored_chunk_rows(array, root), array.chunks[0]
    for row in range(math.ceil(length / per_chunk)):
        if row not in rows:
            return row * per_chunk
    return length


class DemoStore:
    """A task's demonstration store: lazy array access, episode bookkeeping, validation and commits.

    ``DemoStore.open(path)`` for reading (errors unless collection finished); ``mode="r+"`` to append
    (truncates an uncommitted tail left by a killed writer); ``DemoStore.create`` for a new store.
    """

    def __init__(self, path: Path, group: zarr.Group, mode: str) -> None:
        self.path, self.mode, self._group = path, mode, group
        self._load_index()

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike, layout: StoreLayout, attrs: dict[str, Any]) -> DemoStore:
        """A new, empty store at ``path`` (which must not exist) with the given layout and metadata.

        It is built under ``creating_path(path)`` and renamed into place once whole, so a kill at any
        moment leaves either no store or a complete empty one (a leftover is removed by the next create).
        """
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path} already exists; open it with DemoStore.open(path, mode='r+') to append")
        building = creating_path(path)
        if building.exists():  # a creation that was killed: it never held an episode
            shutil.rmtree(building, ignore_errors=True)  # zarr may still be dropping a temporary file in it
            if building.exists():
                shutil.rmtree(building)
        group = zarr.open_group(str(building), mode="w-", zarr_format=2)
        data, meta = group.require_group("data"), group.require_group("meta")
        for name, (frame_shape, dtype, chunk, codec) in layout.arrays().items():
            data.create_array(name, shape=(0, *frame_shape), chunks=(chunk, *frame_shape), dtype=dtype, compressors=codec)
        for name in META_ARRAYS:
            meta.create_array(name, shape=(0,), chunks=(_META_CHUNK,), dtype="int64", compressors=_FLOAT_CODEC)
        group.attrs.update(
            {
                **attrs,
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "layout": asdict(layout),
                "num_episodes": 0,
                "status": STATUS_COLLECTING,
            }
        )
        os.replace(building, path)  # atomic on one filesystem: the store appears whole
        return cls(path, zarr.open_group(str(path), mode="r+"), "r+")

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r", allow_incomplete: bool = False) -> DemoStore:
        """Open and validate a store. mode "r" reads; "r+" appends (implies ``allow_incomplete``).

        Raises NotAStoreError, IncompatibleStoreError, CorruptStoreError or, unless
        ``allow_incomplete``, IncompleteStoreError; each message says how to resume or repair.
        """
        if mode not in ("r", "r+"):
            raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
        path = Path(path)
        if not (path / ".zgroup").is_file():
            raise NotAStoreError(f"{path} is not a zarr store (no .zgroup); collect one with `lift3dvla collect`")
        try:
            group = zarr.open_group(str(path), mode=mode)
            attrs = group.attrs.asdict()
        except Exception as error:  # an unreadable attribute file or group
            raise CorruptStoreError(f"{path}: cannot read the store's metadata ({error}); delete it and re-collect the task") from error
        check_format(path, attrs)
        store = cls(path, group, mode)
        if mode == "r+":
            store.truncate_uncommitted()
        elif not allow_incomplete and store.status == STATUS_COLLECTING:
            raise IncompleteStoreError(
                f"{path} holds {store.num_episodes} of {store.requested_episodes} requested episodes: its collection "
                f"did not finish. Resume it by rerunning the same command: {collection_command(attrs)}"
            )
        if store.status == STATUS_SHORT:
            log.warning("%s holds %d of %d requested episodes (retry limit reached)", path, store.num_episodes, store.requested_episodes)
        return store

    def _corrupt(self, problem: str) -> CorruptStoreError:
        return CorruptStoreError(
            f"{self.path} is corrupt: {problem}. Record the damaged episodes again from their seeds (intact ones "
            f"are kept) with: {collection_command(self.attrs)} --repair"
        )

    def _load_index(self) -> None:
        """Read the committed episode table and check every committed frame is present."""
        self.attrs: dict[str, Any] = self._group.attrs.asdict()
        try:
            self.layout = StoreLayout(**self.attrs["layout"])
            committed = int(self.attrs["num_episodes"])
        except (KeyError, TypeError, ValueError) as error:  # root attributes edited or written by something else
            raise self._corrupt(f"its root attributes lack a valid layout and num_episodes ({error!r})") from error
        try:
            self._arrays = {name: _complete_chunks(self._group[f"data/{name}"]) for name in self.layout.arrays()}
            self._meta = {name: _complete_chunks(self._group[f"meta/{name}"]) for name in META_ARRAYS}
        except KeyError as error:
            raise self._corrupt(f"array {error} is missing") from error
        for name, array in self._meta.items():
            if array.shape[0] < committed or _intact_frames(array, self.path, committed) < committed:
                raise self._corrupt(f"meta/{name} lacks entries of the {committed} committed episodes")
        try:
            self.episode_ends, self.episode_seeds, self.success_steps = (
                self._meta[name][:committed].astype(np.int64) for name in META_ARRAYS
            )
        except Exception as error:  # a chunk file that does not decode (blosc raises RuntimeError)
            raise self._corrupt(f"the meta arrays cannot be read ({error})") from error
        if committed and (self.episode_ends[0] < 1 or np.any(np.diff(self.episode_ends) < 1)):
            raise self._corrupt("meta/episode_ends is not strictly increasing")
        frames = self.num_frames
        for name, (frame_shape, _, _, _) in self.layout.arrays().items():
            array = self._arrays[name]
            if tuple(array.shape[1:]) != frame_shape:
                raise self._corrupt(f"data/{name} has frames of shape {tuple(array.shape[1:])}, its layout says {frame_shape}")
            intact = min(array.shape[0], _intact_frames(array, self.path, frames))
            if intact < frames:
                raise self._corrupt(f"data/{name} holds {intact} whole frames but the committed episodes end at frame {frames}")

    # -- reading -----------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def status(self) -> str:
        return self.attrs["status"]

    @property
    def task(self) -> str:
        return self.attrs["task"]

    @property
    def requested_episodes(self) -> int:
        return int(self.attrs.get("collection", {}).get("episodes", self.num_episodes))

    @property
    def array_names(self) -> tuple[str, ...]:
        return tuple(self._arrays)

    def episode_slice(self, episode: int) -> slice:
        """Frames [start, end) of one episode."""
        if not 0 <= episode < self.num_episodes:
            raise IndexError(f"episode {episode} out of range: {self.path} holds {self.num_episodes} episodes")
        start = int(self.episode_ends[episode - 1]) if episode else 0
        return slice(start, int(self.episode_ends[episode]))

    def episode_lengths(self) -> np.ndarray:
        """(E,) frames per episode."""
        return np.diff(self.episode_ends, prepend=0)

    def array(self, name: str) -> zarr.Array:
        """The lazy zarr array ``data/<name>`` (indexing it reads only the chunks touched)."""
        if name not in self._arrays:
            raise KeyError(f"{self.path} has no data/{name}; it holds {', '.join(self._arrays)}")
        return self._arrays[name]

    def read(self, name: str, frames: int | slice | np.ndarray) -> np.ndarray:
        """Committed frames of ``data/<name>``: an index, a slice or an index array."""
        if isinstance(frames, slice):
            start, stop, step = frames.indices(self.num_frames)
            return self.array(name)[start:stop:step]
        index = np.asarray(frames)
        if index.size and (index.min() < 0 or index.max() >= self.num_frames):
            raise IndexError(f"frame index out of range [0, {self.num_frames}) in {self.path}")
        return self.array(name).get_orthogonal_selection(index) if index.ndim else self.array(name)[int(index)]

    # -- writing -----------------------------------------------------------------------------

    def _require_writable(self) -> None:
        if self.mode != "r+":
            raise PermissionError(f"{self.path} was opened read-only; use DemoStore.open(path, mode='r+')")

    def truncate_uncommitted(self) -> None:
        """Drop frames and meta rows past the last committed episode (a killed writer's tail) and
        zarr's temporary files of interrupted chunk writes."""
        self._require_writable()
        for name, array in self._arrays.items():
            if array.shape[0] > self.num_frames:
                log.info("%s: dropping %d uncommitted frames of data/%s", self.path, array.shape[0] - self.num_frames, name)
                array.resize((self.num_frames, *array.shape[1:]))
        for array in self._meta.values():
            if array.shape[0] > self.num_episodes:
                array.resize((self.num_episodes,))
        for partial in self.path.rglob("*.partial"):
            partial.unlink(missing_ok=True)

    def append_episode(self, frames: dict[str, np.ndarray], seed: int, success_step: int, **attrs: Any) -> None:
        """Write one whole episode and commit it. frames: data array name -> (T, ...) for every array
        of the layout; ``attrs`` are root attributes updated in the same commit."""
        self._require_writable()
        missing = set(self._arrays) - set(frames)
        if missing:
            raise ValueError(f"episode lacks arrays {sorted(missing)}; the store holds {sorted(self._arrays)}")
        length = {len(values) for values in frames.values()}
        if len(length) != 1 or 0 in length:
            raise ValueError(f"episode arrays must share a non-zero length, got {sorted(length)}")
        start, end = self.num_frames, self.num_frames + length.pop()
        for name, array in self._arrays.items():
            array.resize((end, *array.shape[1:]))
            array[start:end] = frames[name]
        episode = self.num_episodes
        for name, value in zip(META_ARRAYS, (end, seed, success_step)):
            array = self._meta[name]
            array.resize((episode + 1,))
            array[episode] = value
        self._group.attrs.update({**attrs, "num_episodes": episode + 1})  # the commit point
        self.episode_ends = np.append(self.episode_ends, end)
        self.episode_seeds = np.append(self.episode_seeds, seed)
        self.success_steps = np.append(self.success_steps, success_step)
        self.attrs.update(attrs, num_episodes=episode + 1)

    def update_attrs(self, **attrs: Any) -> None:
        """Set root attributes (e.g. ``status``)."""
        self._require_writable()
        self._group.attrs.update(attrs)
        self.attrs.update(attrs)

    # -- pickling: DataLoader workers reopen the store instead of sharing zarr handles ---------

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "mode": "r"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        group = zarr.open_group(str(state["path"]), mode="r")
        self.__init__(state["path"], group, "r")


def check_format(path: Path, attrs: dict[str, Any]) -> None:
    """NotAStoreError or IncompatibleStoreError unless root attributes ``attrs`` name our format and version."""
    if attrs.get("format") != FORMAT_NAME:
        raise NotAStoreError(f"{path} is a zarr store but not a lift3dvla demonstration store (no format={FORMAT_NAME!r} attribute)")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise IncompatibleStoreError(
            f"{path} has store format version {attrs.get('format_version')}, this lift3dvla reads version "
            f"{FORMAT_VERSION}; re-collect it into a new directory with: {collection_command(attrs)}"
        )


def collection_command(attrs: dict[str, Any]) -> str:
    """The collection command recorded in a store's metadata (for error messages)."""
    return attrs.get("collection", {}).get("command", "lift3dvla collect --tasks <task> --episodes <N> --out <dir>")
