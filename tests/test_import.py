"""`lift3dvla import`: RGB-D episodes and ready-made clouds into demonstration stores, checked against
brute-force lifting written here in the file's own camera convention, flipped conventions, resume
after a kill, several MetaWorld cameras fused, the worked example against `collect`, and 7-D / 14-D
actions through the single-task policy and the VLA."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import halfway_swapped

import lift3dvla.envs  # noqa: F401  (rendering set-up before MuJoCo loads)
from lift3dvla.cli import main
from lift3dvla.data import ActionChunkDataModule, DemoStore, GeometryDataModule, IncompatibleStoreError, store_path
from lift3dvla.data.importer import ImportConfig, import_episodes
from lift3dvla.data.store import writer_lock
from lift3dvla.geometry import crop_mask, farthest_point_sample, resample_indices

ROOT = Path(__file__).resolve().parents[1]
BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
BOX_FLAGS = ["--crop-min", "-1,-1,-1", "--crop-max", "1,1,1"]
INSTRUCTION = "put the cube in the bowl"


# -- synthetic files ---------------------------------------------------------------------------------


def opencv_look_at(eye, target, down=(0.0, 0.0, -1.0)) -> np.ndarray:
    """Camera-to-world (4, 4) of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    y = np.asarray(down, float) - np.dot(down, z) * z
    y /= np.linalg.norm(y)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def opencv_to_opengl(camera: dict) -> dict:
    """The same camera as an OpenGL-convention file holds it."""
    k = np.array(camera["intrinsics"], float)
    k[..., 0, 2] += 0.5
    k[..., 1, 2] += 0.5
    return {**camera, "intrinsics": k, "extrinsics": np.asarray(camera["extrinsics"]) @ np.diag([1.0, -1, -1, 1])}


def rgbd_episode(seed: int, frames: int = 3, action_dim: int = 4, state_dim: int = 4, height: int = 12, width: int = 16) -> dict:
    """Two OpenCV cameras: one inside the box looking down (negative depths would land in the box
    behind it), one outside looking along -x; random depths, a few unreadable pixels."""
    rng = np.random.default_rng(seed)
    k = np.array([[10.0, 0, 7.5], [0, 11.0, 5.5], [0, 0, 1]])
    cameras = {}
    for name, eye, target, near, far in (("top", (0, 0, 0.9), (0, 0, -1), 0.3, 1.6), ("side", (3, 0, 0), (0, 0, 0), 2.2, 3.8)):
        depth = rng.uniform(near, far, (frames, height, width)).astype(np.float32)
        poses = np.stack([opencv_look_at(np.add(eye, [0, 0.01 * t, 0]), target, down=(0, 0, -1) if name == "side" else (0, 1, 0)) for t in range(frames)])
        cameras[name] = {"depth": depth, "intrinsics": k, "extrinsics": poses if name == "top" else poses[0],
                         "rgb": rng.integers(0, 256, (frames, height, width, 3), dtype=np.uint8)}
    top = cameras["top"]["depth"]
    top[0, 0, :4] = [np.nan, -0.5, 0.0, np.inf]  # four unreadable pixels of camera top
    return {"actions": rng.normal(size=(frames, action_dim)), "state": rng.normal(size=(frames, state_dim)), "cameras": cameras}


def cloud_episode(seed: int, counts=(50, 80, 30), action_dim: int = 4, state_dim: int = 4, box=BOX) -> dict:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    span = hi - lo
    xyz = rng.uniform(lo - 0.3 * span, hi + 0.3 * span, (sum(counts), 3)).astype(np.float32)  # some outside the box
    xyz[5] = np.nan  # one unreadable point
    frames = len(counts)
    return {"actions": rng.normal(size=(frames, action_dim)), "state": rng.normal(size=(frames, state_dim)),
            "points": {"xyz": xyz, "counts": np.asarray(counts), "rgb": rng.integers(0, 256, (sum(counts), 3), dtype=np.uint8)}}


def write_file(path: Path, episodes: dict, instruction: str | None = INSTRUCTION) -> Path:
    """episodes: demo name -> episode dict (``rgbd_episode`` / ``cloud_episode``)."""
    with h5py.File(path, "w") as file:
        data = file.create_group("data")
        if instruction is not None:
            data.attrs["instruction"] = instruction
        for name, episode in episodes.items():
            group = data.create_group(name)
            group["actions"], group["obs/state"] = episode["actions"], episode["state"]
            for camera, arrays in episode.get("cameras", {}).items():
                for key, value in arrays.items():
                    group[f"cameras/{camera}/{key}"] = value
            for key, value in episode.get("points", {}).items():
                group[f"points/{key}"] = value
    return path


def bad_import_files(folder: Path) -> dict[str, str]:
    """One small RGB-D file per bad input of the catalogue (tests/test_bad_input.py), each otherwise
    importable (``ok``): name -> path."""

    def variant(name, change):
        episodes = {"demo_0": rgbd_episode(0), "demo_1": rgbd_episode(1)}
        instruction = change(episodes)
        return str(write_file(folder / f"{name}.hdf5", episodes, INSTRUCTION if instruction is None else instruction))

    def camera(field, value):
        def change(episodes):
            episodes["demo_0"]["cameras"]["side"][field] = value
        return change

    def demo(demo_name, field, value):
        def change(episodes):
            episodes[demo_name][field] = value(episodes[demo_name][field])
        return change

    side = opencv_look_at((3, 0, 0), (0, 0, 0))
    sheared = side.copy()
    sheared[:3, :3] *= 2.0  # scaled: not orthonormal
    last_row = side.copy()
    last_row[3] = [0, 0, 1, 1]

    def integer_depth(episodes):
        for episode in episodes.values():
            for arrays in episode["cameras"].values():
                arrays["depth"] = np.round(np.nan_to_num(arrays["depth"], posinf=0).clip(0) * 1000).astype(np.uint16)

    files = {
        "ok": variant("ok", lambda e: None),
        "intrinsics_of_another_size": variant("intrinsics", camera("intrinsics", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))),
        "not_rigid": variant("not-rigid", camera("extrinsics", sheared)),
        "last_row": variant("last-row", camera("extrinsics", last_row)),
        "short_state": variant("short-state", demo("demo_0", "state", lambda v: v[:2])),
        "long_actions": variant("long-actions", demo("demo_1", "actions", lambda v: np.concatenate([v, v]))),
        "action_size": variant("action-size", demo("demo_1", "actions", lambda v: np.zeros((len(v), 7)))),
        "integer_depth": variant("integer-depth", integer_depth),
    }
    files["instructions"] = variant("instructions", lambda e: None)
    with h5py.File(files["instructions"], "a") as file:
        file["data/demo_1"].attrs["instruction"] = "open the drawer"
    return files


def run(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.err + captured.out


def import_argv(source, out, *extra) -> list[str]:
    return ["import", str(source), "--task", "cube", "--out", str(out), "--no-progress", *extra]


# -- brute-force references --------------------------------------------------------------------------


def reference_rgbd(episode: dict, t: int, names, num_points: int):
    """Lift every pixel in the OpenCV model directly (x = (u - cx) d / fx, y = (v - cy) d / fy, z = d;
    world = R p + t), keep valid depths inside the box, FPS with the torch reference."""
    points = []
    for name in names:
        camera = episode["cameras"][name]
        raw = camera["depth"][t].astype(np.float64)
        valid = np.isfinite(raw.reshape(-1)) & (raw.reshape(-1) > 0)
        depth = np.where(np.isfinite(raw), raw, 0.0)
        k = np.asarray(camera["intrinsics"])
        pose = np.asarray(camera["extrinsics"])
        pose = pose[t] if pose.ndim == 3 else pose
        v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
        p = np.stack([(u - k[0, 2]) * depth / k[0, 0], (v - k[1, 2]) * depth / k[1, 1], depth], -1).reshape(-1, 3)
        world = p @ pose[:3, :3].T + pose[:3, 3]
        keep = valid & crop_mask(torch.from_numpy(world), *BOX).numpy()
        points.append(world[keep])
    cloud = torch.from_numpy(np.concatenate(points)).float()
    return cloud[resample_indices(cloud, num_points)].numpy(), len(cloud)


def assert_same_points(a: np.ndarray, b: np.ndarray, tol: float = 1e-5) -> None:
    distance = torch.cdist(torch.from_numpy(a).double(), torch.from_numpy(b).double())
    assert distance.min(1).values.max() < tol and distance.min(0).values.max() < tol


# -- RGB-D -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rgbd_source(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rgbd")
    episodes = {"demo_0": rgbd_episode(0), "demo_1": rgbd_episode(1, frames=2)}
    return write_file(folder / "episodes.hdf5", episodes), episodes


def test_rgbd_import_equals_lifting_every_pixel_by_hand(rgbd_source, tmp_path, capsys):
    source, episodes = rgbd_source
    code, out = run(import_argv(source, tmp_path, "--camera-convention", "opencv", "--num-points", "32", "--point-colors", *BOX_FLAGS), capsys)
    assert code == 0, out
    store = DemoStore.open(store_path(tmp_path, "cube"))
    assert store.num_episodes == 2 and store.episode_seeds.tolist() == [0, 1] and store.status == "complete"
    assert store.attrs["instruction"] == INSTRUCTION and store.layout.action_dim == 4
    for e, name in enumerate(("demo_0", "demo_1")):
        span = store.episode_slice(e)
        clouds, counts = store.read("point_cloud", span), store.read("crop_count", span)
        for t in range(span.stop - span.start):
            expected, count = reference_rgbd(episodes[name], t, ("side", "top"), 32)  # name order: side is primary
            assert counts[t] == count
            assert_same_points(clouds[t], expected)
        np.testing.assert_allclose(store.read("action", span), episodes[name]["actions"], rtol=1e-6)
    # The four unreadable pixels are masked and counted, per episode and camera, and reported.
    assert store.attrs["import"]["invalid_readings"]["demo_0"] == {"side": 0, "top": 4}
    assert "masked 8 readings" in out and "demo_0: top 4; demo_1: top 4" in out
    # The primary camera's pose, in the MuJoCo convention the lifted encoder reads, heads the attributes.
    side = opencv_to_opengl(episodes["demo_0"]["cameras"]["side"])
    np.testing.assert_allclose(store.attrs["camera"]["camera_to_world"], side["extrinsics"], atol=1e-12)
    assert store.attrs["camera"]["primary"] == "side" and [c["name"] for c in store.attrs["cameras"]] == ["side", "top"]
    assert [c["fixed"] for c in store.attrs["cameras"]] == [True, False]
    assert "moves" not in out  # the primary camera is fixed


def test_point_colours_are_the_lifted_pixels_colours(rgbd_source, tmp_path, capsys):
    source, episodes = rgbd_source
    assert run(import_argv(source, tmp_path, "--camera-convention", "opencv", "--num-points", "16", "--point-colors", "--cameras", "top", *BOX_FLAGS), capsys)[0] == 0
    store = DemoStore.open(store_path(tmp_path, "cube"))
    camera = episodes["demo_0"]["cameras"]["top"]
    depth, k, pose = camera["depth"][1].astype(np.float64), camera["intrinsics"], camera["extrinsics"][1]
    v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
    p = np.stack([(u - k[0, 2]) * depth / k[0, 0], (v - k[1, 2]) * depth / k[1, 1], depth], -1).reshape(-1, 3)
    world = p @ pose[:3, :3].T + pose[:3, 3]
    for point, color in zip(store.read("point_cloud", 1), store.read("point_rgb", 1)):
        pixel = np.linalg.norm(world - point, axis=1).argmin()
        assert (camera["rgb"][1].reshape(-1, 3)[pixel] == color).all()


def test_opengl_file_of_the_same_cameras_gives_the_same_store_and_a_wrong_convention_does_not(rgbd_source, tmp_path, capsys):
    source, episodes = rgbd_source
    flipped = {name: {**e, "cameras": {c: opencv_to_opengl(cam) for c, cam in e["cameras"].items()}} for name, e in episodes.items()}
    gl_source = write_file(tmp_path / "opengl.hdf5", flipped)
    args = ["--num-points", "32", *BOX_FLAGS]
    assert run(import_argv(source, tmp_path / "cv", "--camera-convention", "opencv", *args), capsys)[0] == 0
    assert run(import_argv(gl_source, tmp_path / "gl", "--camera-convention", "opengl", *args), capsys)[0] == 0
    cv, gl = (DemoStore.open(store_path(tmp_path / d, "cube")) for d in ("cv", "gl"))
    a, b = cv.read("point_cloud", slice(None)), gl.read("point_cloud", slice(None))
    for t in range(len(a)):
        assert_same_points(a[t], b[t])
    np.testing.assert_allclose(cv.attrs["cameras"][1]["camera_to_world"], gl.attrs["cameras"][1]["camera_to_world"], atol=1e-12)
    # Read in the wrong convention both cameras look away from the box: refused, naming the frame.
    code, out = run(import_argv(source, tmp_path / "wrong", "--camera-convention", "opengl", *args), capsys)
    assert code == 2 and "data/demo_0 frame 0: the crop box" in out and "keeps none of the cameras side, top points" in out
    assert not (tmp_path / "wrong").exists()


def test_millimetre_depth_needs_its_scale_and_then_matches_metres(rgbd_source, tmp_path, capsys):
    source, episodes = rgbd_source
    millimetres = {}
    for name, episode in episodes.items():
        cameras = {}
        for camera, arrays in episode["cameras"].items():
            depth = np.nan_to_num(arrays["depth"], nan=0.0, posinf=0.0).clip(0)
            cameras[camera] = {**arrays, "depth": np.round(depth * 1000).astype(np.uint16)}
        millimetres[name] = {**episode, "cameras": cameras}
    mm_source = write_file(tmp_path / "mm.hdf5", millimetres)
    code, out = run(import_argv(mm_source, tmp_path / "no-scale", "--camera-convention", "opencv", *BOX_FLAGS), capsys)
    assert code == 2 and "data/demo_0/cameras/side/depth: is uint16: give --depth-scale" in out
    assert not (tmp_path / "no-scale").exists()  # refused before anything is written
    args = ["--camera-convention", "opencv", "--num-points", "64", *BOX_FLAGS]
    assert run(import_argv(mm_source, tmp_path / "mm", "--depth-scale", "0.001", *args), capsys)[0] == 0
    assert run(import_argv(source, tmp_path / "m", *args), capsys)[0] == 0
    a, b = (DemoStore.open(store_path(tmp_path / d, "cube")).read("point_cloud", slice(None)) for d in ("mm", "m"))
    nearest = torch.cdist(torch.from_numpy(a), torch.from_numpy(b)).min(-1).values
    assert nearest.median() < 0.002  # rounding to millimetres moves a point by under 2 mm at these depths


# -- ready-made clouds -------------------------------------------------------------------------------


def test_cloud_import_crops_and_samples_as_collect_does(tmp_path, capsys):
    episode = cloud_episode(0)
    source = write_file(tmp_path / "clouds.hdf5", {"demo_3": episode})
    code, out = run(import_argv(source, tmp_path / "out", "--num-points", "40", "--point-colors", *BOX_FLAGS), capsys)
    assert code == 0, out
    store = DemoStore.open(store_path(tmp_path / "out", "cube"))
    assert store.episode_seeds.tolist() == [3]
    offsets = np.concatenate([[0], np.cumsum(episode["points"]["counts"])])
    xyz, rgb = episode["points"]["xyz"], episode["points"]["rgb"]
    for t in range(3):
        points, colors = xyz[offsets[t] : offsets[t + 1]], rgb[offsets[t] : offsets[t + 1]]
        keep = np.isfinite(points).all(1)
        points, colors = points[keep], colors[keep]
        inside = crop_mask(torch.from_numpy(points), *BOX).numpy()
        points, colors = points[inside], colors[inside]
        assert store.read("crop_count", t) == len(points)
        if len(points) >= 40:
            index = farthest_point_sample(torch.from_numpy(points)[None], 40)[0].numpy()
        else:  # too few: every point once, then repeats (and crop_count says so)
            index = np.arange(40) % len(points)
        np.testing.assert_array_equal(store.read("point_cloud", t), points[index])
        np.testing.assert_array_equal(store.read("point_rgb", t), colors[index])
    assert store.attrs["import"]["invalid_readings"]["demo_3"] == {"points": 1}
    assert store.attrs["camera"]["camera_to_world"] == np.eye(4).tolist()  # no pose given: the world axes


# -- resume, settings --------------------------------------------------------------------------------


def test_a_killed_import_resumes_to_the_uninterrupted_store(tmp_path, monkeypatch, capsys):
    source = write_file(tmp_path / "three.hdf5", {f"demo_{i}": rgbd_episode(i, frames=2) for i in range(3)})
    args = ["--camera-convention", "opencv", "--num-points", "16", *BOX_FLAGS]
    assert run(import_argv(source, tmp_path / "whole", *args), capsys)[0] == 0
    original, calls = DemoStore.append_episode, []

    def killed_mid_second_episode(self, frames, *a, **kw):
        calls.append(1)
        if len(calls) == 2:  # its frames are written, its commit never happens
            for name, array in self._arrays.items():
                array.resize((self.num_frames + len(frames[name]), *array.shape[1:]))
                array[self.num_frames :] = frames[name]
            raise KeyboardInterrupt
        return original(self, frames, *a, **kw)

    monkeypatch.setattr(DemoStore, "append_episode", killed_mid_second_episode)
    with pytest.raises(KeyboardInterrupt):
        main(import_argv(source, tmp_path / "killed", *args))
    monkeypatch.setattr(DemoStore, "append_episode", original)
    path = store_path(tmp_path / "killed", "cube")
    with pytest.raises(Exception, match="did not finish"):
        DemoStore.open(path)
    assert DemoStore.open(path, allow_incomplete=True).num_episodes == 1
    code, out = run(import_argv(source, tmp_path / "killed", *args), capsys)  # the same command resumes
    assert code == 0, out
    whole, resumed = DemoStore.open(store_path(tmp_path / "whole", "cube")), DemoStore.open(path)
    assert resumed.episode_seeds.tolist() == [0, 1, 2] and resumed.status == "complete"
    for name in whole.array_names:
        np.testing.assert_array_equal(whole.read(name, slice(None)), resumed.read(name, slice(None)))
    # A rerun of a finished import writes nothing; other settings are refused, naming the field.
    # (While other jobs may read the store: it takes no writer lock, and every byte stays.)
    before = {file: file.read_bytes() for file in sorted(path.rglob("*")) if file.is_file()}
    with writer_lock(path):
        assert run(import_argv(source, tmp_path / "killed", *args), capsys)[0] == 0
    assert {file: file.read_bytes() for file in sorted(path.rglob("*")) if file.is_file()} == before
    with pytest.raises(IncompatibleStoreError, match="num_points"):
        import_episodes(ImportConfig(str(source), "cube", str(tmp_path / "killed"), "opencv", num_points=8, crop_min=BOX[0], crop_max=BOX[1]))


def test_an_import_leaves_a_repair_swapping_in_its_copy_to_finish(tmp_path, capsys):
    # As for collection (tests/test_collect.py): another process's repair between its two renames holds the lock.
    source = write_file(tmp_path / "two.hdf5", {f"demo_{i}": rgbd_episode(i, frames=2) for i in range(2)})
    args = ["--camera-convention", "opencv", "--num-points", "16", *BOX_FLAGS]
    assert run(import_argv(source, tmp_path / "out", *args), capsys)[0] == 0
    path = store_path(tmp_path / "out", "cube")
    replaced, copy = halfway_swapped(path)
    with writer_lock(path):
        code, out = run(import_argv(source, tmp_path / "out", *args), capsys)
    assert code == 2 and len(out.strip().splitlines()) == 1 and "is being written by pid" in out, out
    assert not path.exists() and replaced.is_dir() and copy.is_dir()
    assert run(import_argv(source, tmp_path / "out", *args), capsys)[0] == 0  # released: the swap is finished
    assert not replaced.exists() and not copy.exists() and DemoStore.open(path).num_episodes == 2


def test_a_damaged_imported_store_is_repaired_from_its_file(tmp_path, capsys):
    from lift3dvla.data import CorruptStoreError

    source = write_file(tmp_path / "three.hdf5", {f"demo_{i}": rgbd_episode(i, frames=2) for i in range(3)})
    args = ["--camera-convention", "opencv", "--num-points", "16", *BOX_FLAGS]
    for out in ("whole", "damaged"):
        assert run(import_argv(source, tmp_path / out, *args), capsys)[0] == 0
    path = store_path(tmp_path / "damaged", "cube")
    (path / "data" / "point_cloud" / "0.0.0").unlink()  # frames 0-7: every episode's clouds
    with pytest.raises(CorruptStoreError, match="lift3dvla import .* --repair"):
        DemoStore.open(path)
    code, out = run(import_argv(source, tmp_path / "damaged", *args, "--repair"), capsys)
    assert code == 0 and "repaired" in out, out
    whole, repaired = DemoStore.open(store_path(tmp_path / "whole", "cube")), DemoStore.open(path)
    for name in whole.array_names:
        np.testing.assert_array_equal(whole.read(name, slice(None)), repaired.read(name, slice(None)))


# -- several MetaWorld cameras -----------------------------------------------------------------------


def test_collect_fuses_several_cameras_with_the_primary_first(tmp_path):
    from lift3dvla.data.collect import CollectConfig, ConfigError, collect
    from lift3dvla.envs import MetaWorldPointCloudEnv

    collect(CollectConfig(tasks=("reach",), episodes=1, out=str(tmp_path), num_points=64, image_size=64, rgb=True, camera="corner, corner2"))
    store = DemoStore.open(store_path(tmp_path, "reach"))
    single = {}
    for name in ("corner", "corner2"):
        env = MetaWorldPointCloudEnv("reach", camera=name, image_size=64, num_points=64, rgb=True)
        obs, info = env.reset(seed=0)
        single[name] = (obs, info["crop_count"])
        env.close()
    # The fused cloud holds every camera's points: the count before FPS is the sum of theirs.
    assert store.read("crop_count", 0) == single["corner"][1] + single["corner2"][1]
    # The primary camera's image and pose, in the keys a single-camera store has (the datasets read them).
    np.testing.assert_array_equal(store.read("rgb", 0), single["corner"][0]["rgb"])
    camera = store.attrs["camera"]
    assert camera["name"] == "corner,corner2" and camera["primary"] == "corner"
    np.testing.assert_array_equal(camera["camera_to_world"], single["corner"][0]["camera_to_world"])
    assert [c["name"] for c in store.attrs["cameras"]] == ["corner", "corner2"]
    np.testing.assert_array_equal(store.attrs["cameras"][1]["camera_to_world"], single["corner2"][0]["camera_to_world"])
    data = GeometryDataModule(str(tmp_path), "reach", batch_size=2, num_points=64, frame_gap=2, val_episodes=0.0)
    data.setup("fit")
    np.testing.assert_array_equal(data.train_dataset[0]["camera_to_world"].numpy(), single["corner"][0]["camera_to_world"])
    with pytest.raises(ConfigError, match="corner more than once"):
        CollectConfig(tasks=("reach",), episodes=1, out=str(tmp_path), camera="corner,corner")


# -- the worked example ------------------------------------------------------------------------------


def load_example():
    spec = importlib.util.spec_from_file_location("import_example", ROOT / "scripts" / "import_example.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("import_example", module)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # the worked example end to end: import, then both stages' fits
def test_worked_example_matches_collect_and_trains(tmp_path, capsys):
    from lightning.pytorch import Trainer

    from lift3dvla.data.collect import CollectConfig, collect
    from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
    from lift3dvla.training import GCMAE, SingleTaskPolicy

    example = load_example()
    source = tmp_path / "reach.hdf5"
    seeds = example.write_example(source, "reach", episodes=2, image_size=96, convention="opencv", millimetres=True)
    code, out = run(example.import_command(source, "reach", tmp_path / "data", 256, 96, "opencv", True), capsys)
    assert code == 0, out
    collect(CollectConfig(tasks=("reach",), episodes=2, out=str(tmp_path / "collected"), num_points=256, image_size=96, camera="corner,corner2"))
    imported, collected = DemoStore.open(store_path(tmp_path / "data", "reach")), DemoStore.open(store_path(tmp_path / "collected", "reach"))
    assert imported.episode_seeds.tolist() == collected.episode_seeds.tolist() == seeds
    assert imported.num_frames == collected.num_frames
    a, b = imported.read("point_cloud", slice(None)), collected.read("point_cloud", slice(None))
    nearest = torch.cdist(torch.from_numpy(a), torch.from_numpy(b)).min(-1).values  # T N
    assert nearest.median() < 0.01
    np.testing.assert_array_equal(imported.read("rgb", slice(None)), collected.read("rgb", slice(None)))
    np.testing.assert_array_equal(imported.read("action", slice(None)), collected.read("action", slice(None)))
    np.testing.assert_allclose(imported.attrs["camera"]["camera_to_world"], collected.attrs["camera"]["camera_to_world"], atol=1e-6)

    trainer = dict(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                   enable_model_summary=False, limit_val_batches=1, num_sanity_val_steps=0, default_root_dir=tmp_path)
    gcmae = GCMAE(encoder=LiftedPointEncoder(depth=1, num_groups=16, group_size=8))
    geometry = GeometryDataModule(str(tmp_path / "data"), "reach", batch_size=4, num_points=256, frame_gap=4, val_episodes=0.5)
    Trainer(**trainer).fit(gcmae, datamodule=geometry)
    chunks = ActionChunkDataModule(str(tmp_path / "data"), "reach", batch_size=8, num_points=256, val_episodes=0.5)
    policy = SingleTaskPolicy(chunks.state_dim, chunks.action_dim, encoder=PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), hidden_dim=32)
    Trainer(**trainer).fit(policy, datamodule=chunks)
    assert policy.policy.env["camera"] == "corner,corner2"  # rollouts would rebuild the fused observation


# -- 7-D and 14-D actions ----------------------------------------------------------------------------


@pytest.mark.parametrize("action_dim, state_dim", [(7, 8), (14, 16)])
def test_seven_and_fourteen_dimensional_actions_train_and_predict(action_dim, state_dim, tmp_path, capsys):
    from lightning.pytorch import Trainer

    from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
    from lift3dvla.models.language import LLMConfig
    from lift3dvla.models.vla import ActionLayersConfig
    from lift3dvla.training import LayerwiseVLA, SingleTaskPolicy
    from lift3dvla.training.optim import AdamWConfig

    box = ((-0.5, 0.2, 0.005), (0.5, 1.0, 0.6))  # MetaWorld's: the lifted encoder's default workspace
    episodes = {f"demo_{i}": cloud_episode(i, counts=(90,) * 6, action_dim=action_dim, state_dim=state_dim, box=box) for i in range(3)}
    source = write_file(tmp_path / "arm.hdf5", episodes)
    code, out = run(["import", str(source), "--task", "arm", "--out", str(tmp_path / "data"), "--num-points", "32", "--no-progress"], capsys)
    assert code == 0 and f"action {action_dim}-D" in out, out
    trainer = dict(accelerator="cpu", max_steps=3, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                   enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path)

    def data(horizon):
        return ActionChunkDataModule(str(tmp_path / "data"), "arm", batch_size=6, num_points=32, horizon=horizon, val_episodes=0.34)

    stores = data(2)
    sizes = {"state_dim": stores.state_dim, "action_dim": stores.action_dim}  # what ``lift3dvla fit`` links from the data
    assert sizes == {"state_dim": state_dim, "action_dim": action_dim}
    policy = SingleTaskPolicy(encoder=PointNetEncoder(embed_dim=32, hidden_dims=(16, 32)), hidden_dim=32, horizon=2, execute_steps=2,
                              **sizes)
    vla = LayerwiseVLA(encoder=LiftedPointEncoder(depth=1, num_groups=8, group_size=8, trainable="none"),
                       llm=LLMConfig(layers=2, width=32, heads=2), action_layers=ActionLayersConfig(count=2, stride=1), horizon=2,
                       execute_steps=2, optimizer=AdamWConfig(lr=1e-3), **sizes)
    for module in (policy, vla):
        datamodule = data(2)
        fit = Trainer(**trainer)
        fit.fit(module, datamodule=datamodule)
        model = module.policy
        assert (model.state_dim, model.action_dim) == (state_dim, action_dim)
        assert np.isfinite(fit.validate(module, datamodule=datamodule, verbose=False)[0]["val/loss"])
        batch = next(iter(datamodule.val_dataloader()))
        model.eval()
        with torch.no_grad():
            chunk = model.predict_action_chunk(batch)
        assert chunk.shape == (len(batch["state"]), 2, action_dim) and torch.isfinite(chunk).all()
        # Every action dimension (the rotation's too: absolute, as in the paper) has the training split's
        # own range in the checkpoint's normaliser, and predictions come back in it.
        np.testing.assert_array_equal(model.action_normalizer.low.numpy(), datamodule.training_frames()[1].min(0).values.numpy())
        assert model.action_normalizer.low.shape == (action_dim,) and bool(model.action_normalizer.fitted)


def test_help_documents_both_inputs_and_the_conventions(capsys):
    code, out = run(["import", "--help"], capsys)
    assert code == 0
    for phrase in ("cameras/<name>/depth", "extrinsics", "points/xyz", "points/counts", "opencv", "opengl", "--depth-scale"):
        assert phrase in out, phrase


def test_store_names_are_task_names_and_unknown_names_are_still_refused(tmp_path, capsys):
    from lift3dvla.data.datamodules import resolve_store_tasks

    source = write_file(tmp_path / "c.hdf5", {"demo_0": cloud_episode(0, box=((-0.5, 0.2, 0.005), (0.5, 1.0, 0.6)))})
    assert run(import_argv(source, tmp_path / "data", "--num-points", "8"), capsys)[0] == 0
    assert resolve_store_tasks("cube,reach-v3,cube", str(tmp_path / "data")) == ["cube", "reach"]
    with pytest.raises(ValueError, match="unknown MetaWorld task 'cubes'"):
        resolve_store_tasks("cubes", str(tmp_path / "data"))
