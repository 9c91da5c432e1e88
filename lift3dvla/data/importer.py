"""Bring your own robot data: the episodes of one HDF5 file into one demonstration store, as ``collect``
writes it (same layout, validation, kill-safe commits and resume; README "Your own data").

The file (robomimic / LIBERO style, written with h5py; one file per task)::

    data/                                attrs: instruction (str), the task's language instruction
      demo_0/                            one group per episode, imported in the order of their numbers
        actions          (T, A)          float: the action taken at each frame (A = 4, 7, 14, ...)
        obs/state        (T, S)          float: proprioception at each frame
        cameras/<name>/                  RGB-D input: one group per camera
          depth          (T, H, W)       float metres, or integers with --depth-scale (0.001 for mm);
                                         <= 0, NaN, inf: no reading (masked, counted, reported)
          intrinsics     (3, 3) | (T, 3, 3)
          extrinsics     (4, 4) | (T, 4, 4)   camera-to-world, rigid, in --camera-convention
          rgb            (T, H, W, 3)    uint8, optional
        points/                          ready-made clouds (instead of cameras/)
          xyz            (M, 3)          float, world frame: the frames' clouds one after another
          counts         (T,)            int: frame t is xyz[sum(counts[:t]) : sum(counts[:t + 1])]
          rgb            (M, 3)          uint8, optional
          camera_to_world (4, 4)         optional, --camera-convention: the pose the lifted encoder's
                                         front face aligns with (absent: world axes, as front_view=fixed)

Camera conventions (``--camera-convention``, no default: a wrong guess mirrors the cloud):
``opencv`` (OpenCV, ROS optical frames, RealSense): x right, y down, looking along +z; pixel (u, v) is
centred at (u, v). ``opengl`` (OpenGL, MuJoCo): x right, y up, looking along -z; pixel (u, v) is
centred at (u + 0.5, v + 0.5), so a centred camera has cx = W / 2 (MuJoCo's K from fovy). Image row 0 is
the top in both; depth is the distance along the optical axis. Everything is converted to the MuJoCo
convention of ``lift3dvla.geometry.camera`` (T diag(1, -1, -1, 1) and cx, cy + 0.5 for opencv), which
the store's camera attributes are in.

Each frame's cameras are lifted, cropped and fused by the code ``collect`` uses
(``lift3dvla.envs.pointcloud``: ``camera_rays``, ``DepthCrop``, ``fuse_views``, exact FPS); ready-made
clouds go through ``sample_cloud``. Every check runs before the store is touched (``scan``): shapes,
lengths, sizes across episodes, rigid extrinsics, intrinsics that fit the depth images, and a crop that
keeps points in every frame; errors name the episode, camera and field. Episode k's ``episode_seed`` is
its demo number; ``success_step`` is -1 (not known).
"""

from __future__ import annotations

import math
import re
import shlex
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from lift3dvla.data.collect import (
    ConfigError,
    TaskReport,
    add_repair_note,
    camera_attrs,
    check_crop_setting,
    check_output_dir,
    open_task_store,
    package_versions,
)
from lift3dvla.data.repair import Recording, RepairReport, finish_interrupted_repair
from lift3dvla.data.store import STATUS_COMPLETE, DemoStore, StoreLayout, store_path, writer_lock
from lift3dvla.data.workers import BackgroundWriter
from lift3dvla.envs.pointcloud import DEFAULT_CROP_BOX, DepthCrop, DepthView, camera_rays, fuse_views, sample_cloud

CONVENTIONS = {
    "opencv": "x right, y down, looking along +z, pixel (u, v) centred at (u, v)",
    "opengl": "x right, y up, looking along -z (MuJoCo), pixel (u, v) centred at (u + 0.5, v + 0.5)",
}
_DEMO = re.compile(r"^demo_(\d+)$")
_TASK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
# opencv camera frame -> opengl camera frame: y and z flipped
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
_RIGID_TOLERANCE = 1e-4


class ImportFileError(ValueError):
    """A file that cannot be imported; the message names the file, episode, camera and field."""


@dataclass(frozen=True)
class ImportConfig:
    """Everything that decides an import's result (``out`` aside)."""

    source: str
    task: str
    out: str
    camera_convention: str | None = None
    depth_scale: float | None = None
    cameras: tuple[str, ...] | None = None  # None: every camera of the file, in name order; the first is primary
    instruction: str | None = None
    num_points: int = 1024
    crop_min: tuple[float, float, float] = DEFAULT_CROP_BOX[0]
    crop_max: tuple[float, float, float] = DEFAULT_CROP_BOX[1]
    rgb: bool = False
    point_colors: bool = False
    image_size: int = 224

    def __post_init__(self) -> None:
        object.__setattr__(self, "crop_min", tuple(map(float, self.crop_min)))
        object.__setattr__(self, "crop_max", tuple(map(float, self.crop_max)))
        if self.cameras is not None:
            object.__setattr__(self, "cameras", tuple(self.cameras))
        if not _TASK.match(self.task):
            raise ConfigError("task", f"must be a store name of letters, digits, '.', '_' and '-' (not starting with '.' or '-'), got {self.task!r}")
        for name in ("num_points", "image_size"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be >= 1, got {getattr(self, name)}")
        if self.camera_convention is not None and self.camera_convention not in CONVENTIONS:
            raise ConfigError("camera_convention", f"must be one of {', '.join(CONVENTIONS)}, got {self.camera_convention!r}")
        if self.depth_scale is not None and not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise ConfigError("depth_scale", f"must be a positive number of metres per depth unit (0.001 for millimetres), got {self.depth_scale}")
        if self.cameras is not None and (not self.cameras or len(set(self.cameras)) != len(self.cameras) or not all(self.cameras)):
            raise ConfigError("cameras", f"must name each camera once, got {','.join(self.cameras)!r}")
        check_crop_setting(self.crop_min, self.crop_max)

    @property
    def tasks(self) -> tuple[str, ...]:
        return (self.task,)

    def settings(self) -> dict:
        """The fields a resumed store must have been imported with."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items() if key != "out"}

    def command(self) -> str:
        """The CLI command that reproduces (and resumes) this import."""
        parts = ["lift3dvla", "import", self.source, "--task", self.task, "--out", self.out]
        defaults = ImportConfig(source=".", task="t", out=".")
        for name in ("camera_convention", "depth_scale", "cameras", "instruction", "num_points", "crop_min", "crop_max", "image_size"):
            value = getattr(self, name)
            if value != getattr(defaults, name):
                text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
                parts += [f"--{name.replace('_', '-')}", text]
        parts += [flag for flag, on in (("--rgb", self.rgb), ("--point-colors", self.point_colors)) if on]
        return shlex.join(parts)


# -- reading and checking the file ---------------------------------------------------------------


@dataclass
class CameraSource:
    """One camera of one episode, checked. intrinsics (T, 3, 3) and extrinsics (T, 4, 4) are already in
    the MuJoCo convention; depth and rgb are the file's datasets, read a frame at a time."""

    name: str
    depth: h5py.Dataset
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    rgb: h5py.Dataset | None
    fixed: bool  # the same pose at every frame

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depth.shape[1]), int(self.depth.shape[2])


@dataclass
class EpisodeSource:
    """One episode of the file, checked: its cameras (RGB-D) or clouds, states and actions."""

    name: str  # demo_<number>
    number: int
    length: int
    actions: h5py.Dataset
    states: h5py.Dataset
    cameras: list[CameraSource] = field(default_factory=list)
    points: h5py.Group | None = None
    offsets: np.ndarray | None = None  # (T + 1,) cloud start of each frame in points/xyz
    pose: np.ndarray | None = None  # clouds: the (4, 4) front-face pose, MuJoCo convention


@dataclass
class ImportPlan:
    """What ``scan`` found: the episodes to import and what every one of them shares."""

    kind: str  # "rgbd" or "clouds"
    episodes: list[EpisodeSource]
    camera_names: list[str]
    instruction: str
    state_dim: int
    action_dim: int
    invalid: dict[str, dict[str, int]] = field(default_factory=dict)  # demo -> camera ("points") -> masked readings
    notes: list[str] = field(default_factory=list)

    def layout(self, config: ImportConfig) -> StoreLayout:
        return StoreLayout(config.num_points, config.image_size, config.rgb, config.point_colors, self.state_dim, self.action_dim, 0)


def _fail(path: str, where: str, problem: str) -> ImportFileError:
    return ImportFileError(f"{path}: {where}: {problem}")


def open_source(path: str | Path) -> h5py.File:
    """The file, read-only; FileNotFoundError / a one-line error for anything that is not HDF5."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (an HDF5 file in the format of README 'Your own data')")
    try:
        return h5py.File(path, "r")
    except OSError as error:
        raise ImportFileError(f"{path}: not an HDF5 file ({error})") from error


def _matrices(path: str, where: str, dataset, length: int, shape: tuple[int, int]) -> np.ndarray:
    """A per-episode (r, c) or per-frame (T, r, c) matrix dataset as (T, r, c) float64, finite."""
    if not isinstance(dataset, h5py.Dataset):
        raise _fail(path, where, f"missing: a {shape[0]}x{shape[1]} matrix, or one per frame ({length}, {shape[0]}, {shape[1]})")
    values = np.asarray(dataset[()], dtype=np.float64)
    if values.shape == shape:
        values = np.broadcast_to(values, (length, *shape))
    elif values.shape != (length, *shape):
        raise _fail(path, where, f"shape {values.shape}, expected {shape} or ({length}, {shape[0]}, {shape[1]}) for the episode's {length} frames")
    if not np.isfinite(values).all():
        raise _fail(path, where, "holds NaN or inf")
    return values


def check_rigid(path: str, where: str, poses: np.ndarray) -> None:
    """Every (4, 4) of ``poses`` (T, 4, 4) must be a rigid transform: orthonormal rotation with det +1,
    last row 0 0 0 1."""
    bottom = np.abs(poses[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    rotation = poses[:, :3, :3]
    orthonormal = np.abs(rotation.transpose(0, 2, 1) @ rotation - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rotation)
    bad = np.flatnonzero((bottom > _RIGID_TOLERANCE) | (orthonormal > _RIGID_TOLERANCE) | (np.abs(det - 1) > _RIGID_TOLERANCE))
    if len(bad):
        t = int(bad[0])
        raise _fail(
            path, where,
            f"frame {t} is not a rigid camera-to-world transform (rotation orthonormal with det +1 to {_RIGID_TOLERANCE}, "
            f"last row 0 0 0 1): |R^T R - I| = {orthonormal[t]:.3g}, det = {det[t]:.4g}, last row {poses[t, 3].tolist()}",
        )


def to_mujoco_convention(intrinsics: np.ndarray, extrinsics: np.ndarray, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, 3) intrinsics and (T, 4, 4) camera-to-world poses of ``convention`` -> MuJoCo's
    (module docstring): opencv's camera frame has y and z flipped, and its pixel centres sit half a
    pixel earlier."""
    if convention == "opengl":
        return intrinsics, extrinsics
    k = intrinsics.copy()
    k[:, 0, 2] += 0.5
    k[:, 1, 2] += 0.5
    return k, extrinsics @ _FLIP


def _check_intrinsics(path: str, where: str, k: np.ndarray, height: int, width: int) -> None:
    fx, fy, skew = k[:, 0, 0], k[:, 1, 1], k[:, 0, 1]
    if (fx <= 0).any() or (fy <= 0).any() or np.abs(k[:, 1, 0]).max() > 0 or np.abs(k[:, 2] - [0, 0, 1]).max() > 1e-9:
        raise _fail(path, where, f"not a pinhole camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: {k[0].tolist()}")
    if np.abs(skew).max() > 1e-9:
        raise _fail(path, where, f"skew {float(skew[0])} is not supported (the lifting assumes square pixel axes): undistort/rectify first")
    cx, cy = k[:, 0, 2], k[:, 1, 2]
    if (cx <= 0).any() or (cx >= width).any() or (cy <= 0).any() or (cy >= height).any():
        t = int(np.flatnonzero((cx <= 0) | (cx >= width) | (cy <= 0) | (cy >= height))[0])
        raise _fail(
            path, where,
            f"principal point ({cx[t]:g}, {cy[t]:g}) at frame {t} is outside the {width}x{height} (W x H) depth images: "
            "depth and intrinsics of mismatched sizes (intrinsics of another resolution?)",
        )


def _episode_names(path: str, data: h5py.Group) -> list[tuple[int, str]]:
    names = []
    for key in data.keys():
        match = _DEMO.match(key)
        if not match or not isinstance(data[key], h5py.Group):
            raise _fail(path, f"data/{key}", "expected only episode groups demo_0, demo_1, ... under data/")
        names.append((int(match.group(1)), key))
    if not names:
        raise _fail(path, "data", "holds no episode: expected groups demo_0, demo_1, ...")
    return sorted(names)


def _vectors(path: str, where: str, dataset) -> h5py.Dataset:
    if not isinstance(dataset, h5py.Dataset) or dataset.ndim != 2 or not np.issubdtype(dataset.dtype, np.number):
        shape = getattr(dataset, "shape", None)
        raise _fail(path, where, f"must be a (T, D) numeric array, got {'nothing' if dataset is None else shape}")
    return dataset


def _camera(path: str, config: ImportConfig, episode: str, group: h5py.Group, name: str, length: int | None) -> CameraSource:
    where = f"data/{episode}/cameras/{name}"
    depth = group.get("depth")
    if not isinstance(depth, h5py.Dataset) or depth.ndim != 3:
        raise _fail(path, f"{where}/depth", f"must be (T, H, W) depth images, got {getattr(depth, 'shape', 'nothing')}")
    if np.issubdtype(depth.dtype, np.integer) and config.depth_scale is None:
        raise _fail(path, f"{where}/depth", f"is {depth.dtype}: give --depth-scale, metres per unit (0.001 for millimetres)")
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise _fail(path, f"{where}/depth", f"must be float metres or integer units, got {depth.dtype}")
    frames, height, width = depth.shape
    if length is not None and frames != length:
        raise _fail(path, f"{where}/depth", f"{frames} frames, the episode's other cameras have {length}")
    intrinsics = _matrices(path, f"{where}/intrinsics", group.get("intrinsics"), frames, (3, 3))
    _check_intrinsics(path, f"{where}/intrinsics", intrinsics, height, width)
    extrinsics = _matrices(path, f"{where}/extrinsics", group.get("extrinsics"), frames, (4, 4))
    check_rigid(path, f"{where}/extrinsics", extrinsics)
    rgb = group.get("rgb")
    if rgb is not None and (not isinstance(rgb, h5py.Dataset) or rgb.shape != (frames, height, width, 3) or rgb.dtype != np.uint8):
        raise _fail(path, f"{where}/rgb", f"must be uint8 ({frames}, {height}, {width}, 3) like its depth, got {getattr(rgb, 'shape', '?')} {getattr(rgb, 'dtype', '')}")
    if rgb is None and config.point_colors:
        raise _fail(path, f"{where}/rgb", "missing: --point-colors needs every camera's rgb")
    k, pose = to_mujoco_convention(intrinsics, extrinsics, config.camera_convention)
    fixed = bool(np.abs(pose - pose[0]).max() == 0)
    return CameraSource(name, depth, k, pose, rgb, fixed)


def _clouds(path: str, config: ImportConfig, episode: EpisodeSource, group: h5py.Group) -> int:
    where = f"data/{episode.name}/points"
    xyz, counts = group.get("xyz"), group.get("counts")
    if not isinstance(xyz, h5py.Dataset) or xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating):
        raise _fail(path, f"{where}/xyz", f"must be float (M, 3) world points, got {getattr(xyz, 'shape', 'nothing')}")
    if not isinstance(counts, h5py.Dataset) or counts.ndim != 1 or not np.issubdtype(counts.dtype, np.integer):
        raise _fail(path, f"{where}/counts", f"must be (T,) integer points per frame, got {getattr(counts, 'shape', 'nothing')}")
    n = counts[()].astype(np.int64)
    if (n < 0).any() or n.sum() != xyz.shape[0]:
        raise _fail(path, f"{where}/counts", f"must be >= 0 and add up to the {xyz.shape[0]} rows of xyz, they add up to {int(n.sum())}")
    rgb = group.get("rgb")
    if rgb is not None and (not isinstance(rgb, h5py.Dataset) or rgb.shape != xyz.shape or rgb.dtype != np.uint8):
        raise _fail(path, f"{where}/rgb", f"must be uint8 {xyz.shape} like xyz, got {getattr(rgb, 'shape', '?')} {getattr(rgb, 'dtype', '')}")
    if rgb is None and config.point_colors:
        raise _fail(path, f"{where}/rgb", "missing: --point-colors needs the clouds' colours")
    episode.points, episode.offsets = group, np.concatenate([[0], np.cumsum(n)])
    if "camera_to_world" in group:
        if config.camera_convention is None:
            raise _fail(path, f"{where}/camera_to_world", f"give --camera-convention ({', '.join(CONVENTIONS)}) to read this pose")
        pose = _matrices(path, f"{where}/camera_to_world", group["camera_to_world"], 1, (4, 4))
        check_rigid(path, f"{where}/camera_to_world", pose)
        episode.pose = to_mujoco_convention(np.eye(3)[None], pose, config.camera_convention)[1][0]
    return len(n)


def _instruction(path: str, config: ImportConfig, data: h5py.Group, episodes: list[tuple[int, str]]) -> str:
    if config.instruction is not None:
        return config.instruction
    texts = {}
    for _, name in episodes:
        text = data[name].attrs.get("instruction", data.attrs.get("instruction"))
        if text is None:
            raise _fail(path, f"data/{name}", "has no instruction: set the attribute data.attrs['instruction'] (or the episode's), or give --instruction")
        texts[name] = text.decode() if isinstance(text, bytes) else str(text)
    first = next(iter(texts.values()))
    other = next((name for name, text in texts.items() if text != first), None)
    if other is not None:
        raise _fail(path, f"data/{other}", f"instruction {texts[other]!r} differs from {episodes[0][1]}'s {first!r}: a store holds one task (one instruction); split the file")
    return first


def scan(source: h5py.File, config: ImportConfig) -> ImportPlan:
    """Check the whole file's structure against ``config`` (no depth or point is read yet); every
    error names the episode, camera and field."""
    path = config.source
    data = source.get("data")
    if not isinstance(data, h5py.Group):
        raise _fail(path, "data", "missing: the episodes live in groups data/demo_0, data/demo_1, ...")
    names = _episode_names(path, data)
    kinds = {}
    for _, name in names:
        has = [key for key in ("cameras", "points") if key in data[name]]
        if len(has) != 1:
            raise _fail(path, f"data/{name}", f"must hold exactly one of cameras/ (RGB-D) or points/ (clouds), it holds {has or 'neither'}")
        kinds[name] = has[0]
    if len(set(kinds.values())) > 1:
        first = names[0][1]
        other = next(name for name, kind in kinds.items() if kind != kinds[first])
        raise _fail(path, f"data/{other}", f"holds {kinds[other]}/ but {first} holds {kinds[first]}/: one input kind per file")
    kind = "rgbd" if kinds[names[0][1]] == "cameras" else "clouds"
    if kind == "rgbd" and config.camera_convention is None:
        raise ConfigError("camera_convention", f"is required for RGB-D input, one of: {'; '.join(f'{k} ({v})' for k, v in CONVENTIONS.items())}")
    if kind == "clouds" and (config.rgb or config.cameras):
        raise ConfigError("rgb" if config.rgb else "cameras", "needs camera images: the file holds ready-made clouds (points/)")
    available = sorted(data[names[0][1]]["cameras"].keys()) if kind == "rgbd" else []
    if kind == "rgbd":
        unknown = [name for name in (config.cameras or ()) if name not in available]
        if unknown:
            raise ConfigError("cameras", f"names {', '.join(unknown)}, not a camera of {names[0][1]}; its cameras: {', '.join(available)}")
    cameras = list(config.cameras or available)
    instruction = _instruction(path, config, data, names)
    plan = ImportPlan(kind, [], cameras, instruction, 0, 0)
    sizes: dict[str, tuple[str, int]] = {}
    for number, name in names:
        group = data[name]
        actions = _vectors(path, f"data/{name}/actions", group.get("actions"))
        states = _vectors(path, f"data/{name}/obs/state", group.get("obs/state"))
        episode = EpisodeSource(name, number, 0, actions, states)
        if kind == "rgbd":
            present = sorted(group["cameras"].keys())
            missing = [camera for camera in cameras if camera not in present]
            if missing:
                raise _fail(path, f"data/{name}/cameras", f"lacks camera {', '.join(missing)} ({names[0][1]} has {', '.join(available)}); every episode needs the same cameras")
            for camera in cameras:
                length = episode.cameras[0].depth.shape[0] if episode.cameras else None
                episode.cameras.append(_camera(path, config, name, group["cameras"][camera], camera, length))
            episode.length = int(episode.cameras[0].depth.shape[0])
            frames_from = f"cameras/{cameras[0]}/depth"
        else:
            episode.length = _clouds(path, config, episode, group["points"])
            frames_from = "points/counts"
        if episode.length < 1:
            raise _fail(path, f"data/{name}/{frames_from}", "holds no frame")
        for field_name, values in (("actions", actions), ("obs/state", states)):
            if values.shape[0] != episode.length:
                raise _fail(path, f"data/{name}/{field_name}", f"{values.shape[0]} rows, but the episode has {episode.length} frames ({frames_from})")
            first = sizes.setdefault(field_name, (name, values.shape[1]))
            if values.shape[1] != first[1]:
                raise _fail(path, f"data/{name}/{field_name}", f"size {values.shape[1]} differs from {first[0]}'s {first[1]}: every episode needs the same {field_name} size")
            if not np.isfinite(values[()]).all():
                raise _fail(path, f"data/{name}/{field_name}", "holds NaN or inf")
        plan.episodes.append(episode)
    plan.state_dim, plan.action_dim = sizes["obs/state"][1], sizes["actions"][1]
    primary = plan.episodes[0].cameras[0] if kind == "rgbd" else None
    if primary is not None and config.rgb and primary.rgb is None:
        raise _fail(path, f"data/{plan.episodes[0].name}/cameras/{primary.name}/rgb", "missing: --rgb stores the primary (first) camera's images")
    if primary is not None and not all(episode.cameras[0].fixed for episode in plan.episodes):
        plan.notes.append(
            f"the primary camera {primary.name} moves: the lifted encoder's front face follows its pose at the first frame "
            "of the first episode; name a fixed camera first in --cameras to align it with a camera that stays put"
        )
    return plan


# -- lifting, cropping, sampling --------------------------------------------------------------------


def _depth_metres(camera: CameraSource, t: int, scale: float | None) -> tuple[np.ndarray, int]:
    """Frame t's depth (H, W) float32 metres with every reading that is not a positive finite number set
    to 0 (never lifted: ``DepthCrop``), and how many there were."""
    depth = camera.depth[t].astype(np.float32) * np.float32(scale or 1.0)
    valid = np.isfinite(depth) & (depth > 0)
    return np.where(valid, depth, np.float32(0)), int(valid.size - valid.sum())


class _Lifter:
    """One episode's frames as fused clouds (or their crop counts only): ``collect``'s pipeline with the
    file's cameras; the rays of a fixed camera are computed once."""

    def __init__(self, config: ImportConfig, episode: EpisodeSource) -> None:
        self.config, self.episode = config, episode
        self.crops = [DepthCrop(config.crop_min, config.crop_max) for _ in episode.cameras]
        self._rays: list[tuple[int, tuple[np.ndarray, np.ndarray]] | None] = [None] * len(episode.cameras)

    def rays(self, index: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        camera = self.episode.cameras[index]
        key = 0 if camera.fixed else t
        cached = self._rays[index]
        if cached is None or cached[0] != key:
            height, width = camera.size
            cached = self._rays[index] = (key, camera_rays(camera.intrinsics[t], camera.extrinsics[t], height, width))
        return cached[1]

    def views(self, t: int, colors: bool) -> tuple[list[DepthView], list[int]]:
        views, invalid = [], []
        for index, camera in enumerate(self.episode.cameras):
            depth, masked = _depth_metres(camera, t, self.config.depth_scale)
            pixel_colors = camera.rgb[t].reshape(-1, 3) if colors else None
            views.append(DepthView(depth, *self.rays(index, t), pixel_colors))
            invalid.append(masked)
        return views, invalid

    def counts(self, t: int) -> tuple[int, list[int]]:
        """Points inside the box at frame t (all cameras) and each camera's masked readings."""
        views, invalid = self.views(t, colors=False)
        inside = sum(len(crop(view.depth, view.rays, view.origin)[0]) for view, crop in zip(views, self.crops))
        return inside, invalid

    def cloud(self, t: int):
        views, _ = self.views(t, colors=self.config.point_colors)
        return fuse_views(views, self.crops, self.config.num_points, colors=self.config.point_colors)


def _frame_cloud(episode: EpisodeSource, t: int, colors: bool) -> tuple[np.ndarray, np.ndarray | None, int]:
    """A ready-made cloud's finite points (and colours) at frame t, and how many were not finite."""
    start, end = int(episode.offsets[t]), int(episode.offsets[t + 1])
    xyz = episode.points["xyz"][start:end].astype(np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    rgb = episode.points["rgb"][start:end][finite] if colors else None
    return xyz[finite], rgb, int(len(xyz) - finite.sum())


def check_depth_and_crop(plan: ImportPlan, config: ImportConfig, episodes: list[EpisodeSource], progress: Callable[[int], None] | None = None) -> None:
    """Every frame of ``episodes``: count the masked readings (into ``plan.invalid``) and refuse a frame
    whose crop keeps no point, naming it, before anything is written."""
    from lift3dvla.geometry import crop_mask

    box = f"min={config.crop_min}, max={config.crop_max} (world frame, metres)"
    for episode in episodes:
        masked = plan.invalid.setdefault(episode.name, {})
        lifter = _Lifter(config, episode) if plan.kind == "rgbd" else None
        for t in range(episode.length):
            if lifter is not None:
                inside, invalid = lifter.counts(t)
                for camera, count in zip(plan.camera_names, invalid):
                    masked[camera] = masked.get(camera, 0) + count
                source = f"cameras {', '.join(plan.camera_names)}"
            else:
                xyz, _, invalid = _frame_cloud(episode, t, colors=False)
                masked["points"] = masked.get("points", 0) + invalid
                inside = int(crop_mask(torch.from_numpy(xyz), config.crop_min, config.crop_max).sum())
                source = "points/xyz"
            if inside == 0:
                raise _fail(config.source, f"data/{episode.name} frame {t}", f"the crop box {box} keeps none of the {source} points; widen --crop-min/--crop-max")
        if progress:
            progress(episode.length)


def episode_frames(plan: ImportPlan, config: ImportConfig, episode: EpisodeSource) -> dict[str, np.ndarray]:
    """One episode as the store's arrays: point_cloud (T, N, 3), crop_count, state, action, and rgb
    (the primary camera's images at --image-size) / point_rgb when asked for."""
    clouds, colors, counts = [], [], []
    lifter = _Lifter(config, episode) if plan.kind == "rgbd" else None
    for t in range(episode.length):
        if lifter is not None:
            cloud = lifter.cloud(t)
        else:
            xyz, rgb, _ = _frame_cloud(episode, t, config.point_colors)
            cloud = sample_cloud(xyz, config.crop_min, config.crop_max, config.num_points, rgb)
        clouds.append(cloud.points)
        colors.append(cloud.colors)
        counts.append(cloud.source_count)
    frames = {
        "point_cloud": np.stack(clouds),
        "crop_count": np.asarray(counts, dtype=np.int32),
        "state": np.asarray(episode.states[()], dtype=np.float32),
        "action": np.asarray(episode.actions[()], dtype=np.float32),
    }
    if config.point_colors:
        frames["point_rgb"] = np.stack(colors)
    if config.rgb:
        frames["rgb"] = square_images(episode.cameras[0].rgb[()], config.image_size)
    return frames


def square_images(images: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3) uint8: unchanged when already that size, else resized
    (bilinear, antialiased; the aspect ratio is not kept, as robomimic's and LIBERO's image stores)."""
    if images.shape[1:3] == (size, size):
        return np.ascontiguousarray(images)
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


# -- the store ---------------------------------------------------------------------------------------


def _cameras_attrs(plan: ImportPlan, config: ImportConfig) -> dict:
    first = plan.episodes[0]
    if plan.kind == "rgbd":
        cameras = [
            {
                "name": camera.name,
                "height": camera.size[0],
                "width": camera.size[1],
                "intrinsics": camera.intrinsics[0].tolist(),
                "camera_to_world": camera.extrinsics[0].tolist(),
                "fixed": all(episode.cameras[i].fixed for episode in plan.episodes),
            }
            for i, camera in enumerate(first.cameras)
        ]
        name = ",".join(plan.camera_names)
    else:
        pose = first.pose if first.pose is not None else np.eye(4)
        cameras = [{"name": "points", "height": None, "width": None, "intrinsics": None, "camera_to_world": pose.tolist(), "fixed": True}]
        name = "points"
    return camera_attrs(name, config.image_size, cameras)


def _store_attrs(plan: ImportPlan, config: ImportConfig) -> dict:
    return {
        "task": config.task,
        "instruction": plan.instruction,
        **_cameras_attrs(plan, config),
        "crop_box": {"min": list(config.crop_min), "max": list(config.crop_max), "frame": "world"},
        "num_points": config.num_points,
        "rgb": config.rgb,
        "point_colors": config.point_colors,
        "versions": {**package_versions(), "h5py": h5py.__version__},
        "collection": {
            "settings": config.settings(),
            "episodes": len(plan.episodes),
            "max_attempts": len(plan.episodes),
            "command": config.command(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
        "import": {"source": str(Path(config.source).resolve()), "input": plan.kind, "camera_convention": config.camera_convention,
                   "depth_scale": config.depth_scale, "invalid_readings": {}},
        "attempts": 0,
    }


def _check_resume(plan: ImportPlan, store, path: Path) -> None:
    """The store's episodes must be the file's first ones, with the same state and action sizes."""
    numbers = [episode.number for episode in plan.episodes[: store.num_episodes]]
    if store.episode_seeds.tolist() != numbers or (store.layout.state_dim, store.layout.action_dim) != (plan.state_dim, plan.action_dim):
        raise ImportFileError(
            f"{path} holds episodes {store.episode_seeds.tolist()[:8]} (state {store.layout.state_dim}-D, action "
            f"{store.layout.action_dim}-D) that are not the first of {plan.episodes[0].name}..{plan.episodes[-1].name} "
            f"in {plan.episodes[0].actions.file.filename}: the file changed; import it into another --out"
        )


def _recorder(plan: ImportPlan, config: ImportConfig, first: int, last: int) -> Recording | None:
    """A repair's ``Recorder``: the first episode numbered first..last, imported again."""
    episode = next((e for e in plan.episodes if first <= e.number <= last), None)
    return None if episode is None else Recording(episode_frames(plan, config, episode), episode.number, -1, failed=0)


def _write_remaining(plan: ImportPlan, config: ImportConfig, path: Path, progress: ImportProgressFn | None,
                     repair: bool) -> tuple[DemoStore, RepairReport | None, int]:
    """Open (or create, or repair) the store and commit the plan's episodes it lacks, one by one; the
    store, the repair's report and the frames written."""
    total = len(plan.episodes)
    store, repaired = open_task_store(
        path, plan.layout(config), partial(_store_attrs, plan, config),
        {"episodes": total, "max_attempts": total, "command": config.command()},
        partial(_recorder, plan, config) if repair else None,
    )
    record = dict(store.attrs["import"])
    invalid = dict(record.get("invalid_readings", {}))
    committed, frames, writer, start = store.num_episodes, 0, BackgroundWriter(), time.perf_counter()
    try:
        if progress:
            progress(config.task, committed, total, 0, 0.0, "importing")
        for episode in plan.episodes[store.num_episodes:]:
            # Lifting and FPS of this episode run while the previous one is compressed and written.
            episode_arrays = episode_frames(plan, config, episode)
            invalid[episode.name] = plan.invalid.get(episode.name, {})
            committed += 1
            writer.submit(store.append_episode, episode_arrays, episode.number, -1, attempts=committed,
                          **{"import": {**record, "invalid_readings": dict(invalid)}})
            frames += episode.length
            if progress:
                progress(config.task, committed, total, frames, time.perf_counter() - start, "importing")
        writer.submit(store.update_attrs, status=STATUS_COMPLETE)
    finally:
        writer.close()
    return store, repaired, frames


# (task, episodes done, episodes in all, frames this run, seconds this run, phase)
ImportProgressFn = Callable[[str, int, int, int, float, str], None]


def import_episodes(config: ImportConfig, progress: ImportProgressFn | None = None, repair: bool = False) -> tuple[TaskReport, ImportPlan]:
    """Import (or resume importing) ``config.source`` into ``<out>/<task>.zarr``. Everything is checked
    first (``scan``, then every remaining frame's depth and crop) and nothing is written before;
    episodes are then committed one by one (``DemoStore.append_episode``), so a kill keeps every whole
    one and a rerun continues with the next; a rerun of a finished import writes nothing."""
    path = store_path(config.out, config.task)
    finish_interrupted_repair(path)
    check_output_dir(config, repair)
    start = time.perf_counter()
    with open_source(config.source) as source:
        plan = scan(source, config)
        done, existing = 0, None
        if path.exists() and not repair:
            existing = DemoStore.open(path, allow_incomplete=True)
            _check_resume(plan, existing, path)
            done = existing.num_episodes
        remaining = plan.episodes[done:]
        total = len(plan.episodes)
        if existing is not None and not remaining and existing.status == STATUS_COMPLETE:
            store, repaired, frames = existing, None, 0  # finished: only read (jobs may be training on it)
        else:
            checked = [0]

            def checking(frames: int) -> None:
                checked[0] += 1
                if progress:
                    progress(config.task, done + checked[0], total, 0, time.perf_counter() - start, "checking")

            check_depth_and_crop(plan, config, remaining, checking)
            Path(config.out).mkdir(parents=True, exist_ok=True)
            with writer_lock(path):
                store, repaired, frames = _write_remaining(plan, config, path, progress, repair)
    report = TaskReport(config.task, total, store.num_episodes, store.num_episodes, frames, time.perf_counter() - start, str(store.path))
    masked = {name: counts for name, counts in plan.invalid.items() if any(counts.values())}
    if masked:
        total_masked = sum(sum(c.values()) for c in masked.values())
        shown = "; ".join(f"{name}: " + ", ".join(f"{camera} {count}" for camera, count in counts.items() if count) for name, counts in list(masked.items())[:4])
        report.notes.append(f"masked {total_masked} readings that were NaN, inf or <= 0 (never lifted; per episode in the store's import.invalid_readings): {shown}")
    report.notes.extend(plan.notes)
    add_repair_note(report, repaired, start)
    return report, plan
