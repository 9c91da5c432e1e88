"""Collection: the CLI's checks, store contents, resume, kill-safety, corruption detection and repair."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import halfway_swapped, small_config

from lift3dvla.cli import main as cli
from lift3dvla.data.collect import CollectConfig, check_output_dir, collect
from lift3dvla.data.repair import RepairReport, repair_store, repairing_path, replaced_path
from lift3dvla.data.store import (
    CorruptStoreError,
    DemoStore,
    IncompatibleStoreError,
    IncompleteStoreError,
    NotAStoreError,
    StoreBusyError,
    StoreError,
    lock_path,
    store_path,
    writer_lock,
)
from lift3dvla.envs import MetaWorldPointCloudEnv

SMALL_FLAGS = ["--tasks", "reach", "--num-points", "64", "--no-rgb", "--no-progress"]


def assert_whole(store: DemoStore, episodes: int) -> None:
    """Exactly ``episodes`` committed, whole episodes: increasing ends, arrays sized to the last end,
    unique seeds, success inside each episode."""
    assert store.num_episodes == episodes
    ends = store.episode_ends
    assert ends[0] > 0 and np.all(np.diff(ends) > 0)
    for name in store.array_names:
        assert store.array(name).shape[0] == ends[-1], name
    assert len(set(store.episode_seeds.tolist())) == episodes
    assert np.all(store.success_steps >= 0) and np.all(store.success_steps + 5 == store.episode_lengths())


def copy_store(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    shutil.copytree(src, dst)
    return dst


# -- bad input, before any work -------------------------------------------------------------------


def test_unknown_task_lists_valid_names(tmp_path, capsys):
    assert cli(["collect", "--tasks", "reach,open-drawer", "--episodes", "1", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--tasks" in err and "open-drawer" in err and "drawer-open" in err and "paper13" in err
    assert not (tmp_path / "x").exists()


def test_zero_episodes_names_the_flag(tmp_path, capsys):
    assert cli(["collect", "--episodes", "0", "--out", str(tmp_path / "x"), *SMALL_FLAGS]) == 2
    assert "--episodes must be >= 1, got 0" in capsys.readouterr().err


def test_bad_crop_flags(tmp_path, capsys):
    assert cli(["collect", "--episodes", "1", "--out", str(tmp_path), "--crop-min", "0,0", *SMALL_FLAGS]) == 2
    assert "--crop-min" in capsys.readouterr().err
    assert cli(["collect", "--episodes", "1", "--out", str(tmp_path), "--crop-min", "0,0,1", "--crop-max", "1,1,0", *SMALL_FLAGS]) == 2
    assert "--crop-min" in capsys.readouterr().err


def test_negative_crop_values_are_taken_as_the_readme_writes_them():
    from lift3dvla.cli.collect import attach_coordinates, build_parser

    argv = ["--tasks", "reach", "--out", "x", "--crop-min", "-0.5,0.2,0.005", "--crop-max", "0.5,1.0,0.6", "--episodes", "-1"]
    args = build_parser().parse_args(attach_coordinates(argv))
    assert tuple(args.crop_min) == (-0.5, 0.2, 0.005) and tuple(args.crop_max) == (0.5, 1.0, 0.6)
    assert args.episodes == -1  # only the coordinate flags are rewritten (main then refuses -1)
    assert attach_coordinates(["--crop-min", "-.5,0,0"]) == ["--crop-min=-.5,0,0"]


def test_crop_box_that_removes_every_point(tmp_path, capsys):
    start = time.perf_counter()
    code = cli(["collect", "--episodes", "1", "--out", str(tmp_path), "--crop-min", "5,5,5", "--crop-max", "6,6,6", *SMALL_FLAGS])
    assert code == 2 and time.perf_counter() - start < 30
    assert "crop box min=(5.0, 5.0, 5.0)" in capsys.readouterr().err
    assert not store_path(tmp_path, "reach").exists()


def test_output_dir_holding_something_else_is_untouched(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "other.zarr").mkdir()
    code = cli(["collect", "--episodes", "1", "--out", str(tmp_path), *SMALL_FLAGS])
    assert code == 2
    err = capsys.readouterr().err
    assert "not lift3dvla demonstration stores" in err and "notes.txt" in err and "other.zarr" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "other.zarr"]
    assert (tmp_path / "notes.txt").read_text() == "mine"
    file_out = tmp_path / "notes.txt"
    assert cli(["collect", "--episodes", "1", "--out", str(file_out), *SMALL_FLAGS]) == 2


def test_store_with_other_settings_is_refused(small_store_dir, tmp_path):
    copy_store(store_path(small_store_dir, "reach"), tmp_path)
    with pytest.raises(IncompatibleStoreError, match="num_points: store has 64, asked for 128"):
        collect(small_config(tmp_path, num_points=128))


# -- what a collection writes -----------------------------------------------------------------------


def test_store_contents_and_metadata(small_store):
    assert_whole(small_store, 3)
    attrs = small_store.attrs
    assert attrs["task"] == "reach" and attrs["instruction"] == "reach the goal position with the gripper"
    assert attrs["status"] == "complete" and attrs["num_points"] == 64 and not attrs["rgb"]
    assert np.array(attrs["camera"]["intrinsics"]).shape == (3, 3) and np.array(attrs["camera"]["camera_to_world"]).shape == (4, 4)
    assert attrs["crop_box"]["min"] == [-0.5, 0.2, 0.005] and {"metaworld", "mujoco", "zarr", "lift3dvla"} <= set(attrs["versions"])
    assert attrs["collection"]["command"].startswith("lift3dvla collect --tasks reach --episodes 3")
    assert small_store.episode_seeds.tolist() == [0, 1, 2]
    assert small_store.read("point_cloud", slice(None)).shape == (small_store.num_frames, 64, 3)
    # The simulator's full observation, every frame; its first four entries are the policy's state.
    env_state = small_store.read("env_state", slice(None))
    assert env_state.shape == (small_store.num_frames, 39) and np.isfinite(env_state).all()
    np.testing.assert_array_equal(env_state[:, :4], small_store.read("state", slice(None)))
    assert np.ptp(env_state[:, :3], axis=0).min() > 0.01  # the hand moves
    # zarr format 2, the anchors' layout: data/* and meta/episode_ends.
    root = zarr.open_group(str(small_store.path), mode="r")
    assert root.metadata.zarr_format == 2
    assert root["meta/episode_ends"][:].tolist() == small_store.episode_ends.tolist()


def test_replaying_an_episode_reproduces_it(small_store):
    """Same seed -> identical arrays: the stored actions, replayed from the stored seed, give back the
    stored clouds and states, and success holds over the final 5 frames."""
    env = MetaWorldPointCloudEnv("reach", num_points=64)
    span = small_store.episode_slice(1)
    clouds, states, actions = (small_store.read(name, span) for name in ("point_cloud", "state", "action"))
    obs, _ = env.reset(seed=int(small_store.episode_seeds[1]))
    successes = []
    for t in range(len(actions)):
        np.testing.assert_array_equal(obs["point_cloud"], clouds[t])
        np.testing.assert_array_equal(obs["state"], states[t])
        obs, _, _, _, info = env.step(actions[t])
        successes.append(info["success"])
    assert all(successes[-5:]) and int(small_store.success_steps[1]) == len(actions) - 5
    env.close()


def test_same_seed_collects_identical_stores(small_store, tmp_path):
    collect(small_config(tmp_path, episodes=2))
    again = DemoStore.open(store_path(tmp_path, "reach"))
    frames = again.num_frames
    assert again.episode_ends.tolist() == small_store.episode_ends[:2].tolist()
    for name in small_store.array_names:
        np.testing.assert_array_equal(again.read(name, slice(None)), small_store.read(name, slice(0, frames)), err_msg=name)


def test_rerun_resumes_and_extends(small_store, small_store_dir, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    copy_store(store_path(small_store_dir, "reach"), out)
    assert cli(["collect", "--episodes", "3", "--out", str(out), *SMALL_FLAGS]) == 0  # already complete
    store = DemoStore.open(store_path(out, "reach"))
    assert store.num_episodes == 3 and store.attrs["attempts"] == 3
    assert cli(["collect", "--episodes", "4", "--out", str(out), *SMALL_FLAGS]) == 0
    store = DemoStore.open(store_path(out, "reach"))
    assert_whole(store, 4)
    assert store.episode_seeds.tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(store.read("point_cloud", slice(0, small_store.num_frames)), small_store.read("point_cloud", slice(None)))


def test_rerun_of_a_finished_collection_writes_nothing(small_store_dir, tmp_path):
    # Other processes may be training on the store: a rerun must not mark it unfinished, even briefly
    # (a sweep's trial opening it then failed as incomplete). With nothing to do it takes no lock either.
    out = tmp_path / "out"
    path = copy_store(store_path(small_store_dir, "reach"), out.mkdir() or out)
    before = files(path)
    with writer_lock(path):
        assert cli(["collect", "--episodes", "3", "--out", str(out), *SMALL_FLAGS]) == 0
    assert files(path) == before


def test_a_second_writer_is_refused_and_changes_nothing(small_store_dir, tmp_path, capsys):
    out = tmp_path / "out"
    path = copy_store(store_path(small_store_dir, "reach"), out.mkdir() or out)
    before = files(path)
    with writer_lock(path):
        with pytest.raises(StoreBusyError, match=f"pid {os.getpid()}"):
            with writer_lock(path):
                pass
        assert cli(["collect", "--episodes", "4", "--out", str(out), *SMALL_FLAGS]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is being written by pid" in err and "reach.zarr" in err
    assert files(path) == before  # its temporary files and tail are the holder's, untouched
    assert cli(["collect", "--episodes", "4", "--out", str(out), *SMALL_FLAGS]) == 0  # released on exit
    assert_whole(DemoStore.open(path), 4)


def test_a_repair_swapping_in_its_copy_is_left_to_finish(small_store_dir, tmp_path, capsys):
    # Another process's repair between the two renames of its swap (the store set aside, the whole copy
    # not yet moved in) holds the lock: finishing "its interrupted swap" then would race its next rename.
    out = tmp_path / "out"
    path = copy_store(store_path(small_store_dir, "reach"), out.mkdir() or out)
    replaced, copy = halfway_swapped(path)
    before = (files(replaced), files(copy))
    with writer_lock(path):
        assert cli(["collect", "--episodes", "3", "--out", str(out), *SMALL_FLAGS]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is being written by pid" in err and "reach.zarr" in err
    assert not path.exists() and (files(replaced), files(copy)) == before
    # Its holder killed (the lock released): the rerun finishes the swap, then the store is complete as it was.
    assert cli(["collect", "--episodes", "3", "--out", str(out), *SMALL_FLAGS]) == 0
    assert not replaced.exists() and not copy.exists() and files(path) == before[1]


def test_rejections_and_retry_limit(tmp_path, capsys):
    # Reach cannot succeed within 10 steps: every attempt is rejected until the limit (2 per episode).
    code = cli(["collect", "--episodes", "2", "--out", str(tmp_path), "--max-steps", "10", "--attempts-per-episode", "2", *SMALL_FLAGS])
    assert code == 1
    captured = capsys.readouterr()
    assert "SHORT: reach has 0 of 2 episodes (2 missing)" in captured.err and "4 attempts" in captured.err
    store = DemoStore.open(store_path(tmp_path, "reach"))
    assert store.status == "short" and store.num_episodes == 0 and store.attrs["attempts"] == 4


@pytest.mark.slow  # spawned collection workers
def test_two_workers_write_one_store_each(tmp_path):
    config = CollectConfig(tasks=("reach", "button-press"), episodes=1, out=str(tmp_path), num_points=64, rgb=False, workers=2)
    events = []
    reports = collect(config, progress=lambda *event: events.append(event))
    assert [r.task for r in reports] == ["reach", "button-press"] and all(r.kept == 1 for r in reports)
    assert {event[0] for event in events} == {"reach", "button-press"}  # progress from both processes
    for task in config.tasks:
        assert_whole(DemoStore.open(store_path(tmp_path, task)), 1)


# -- interruption, corruption, repair ----------------------------------------------------------------


def _kill_mid_write(command: list[str], path: Path, episodes: int) -> bool:
    """Run the CLI and SIGKILL it while it writes an episode after the first commit (frames appended,
    commit pending); failing to catch that moment, once one episode short of done. Returns whether
    the kill landed mid-write."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline, mid_write = time.monotonic() + 240, False
    while time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.005)
        try:
            store = DemoStore.open(path, allow_incomplete=True)
            appended = json.loads((path / "data" / "rgb" / ".zarray").read_text())["shape"][0]
        except (StoreError, OSError, ValueError, KeyError):  # not created yet, or caught between two files
            continue
        mid_write = store.num_episodes >= 1 and appended > store.num_frames
        if mid_write or store.num_episodes >= episodes - 1:
            break
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert DemoStore.open(path, allow_incomplete=True).num_episodes >= 1, process.stderr.read().decode()[-2000:]
    return mid_write


@pytest.mark.slow  # a subprocess killed mid-write; in-process: test_uncommitted_tail_is_invisible_then_truncated
def test_sigkill_mid_write_then_rerun_gives_exactly_n_whole_episodes(small_store, tmp_path):
    out, episodes = tmp_path / "out", 5
    # With images an episode's write takes long enough to be caught in the act.
    flags = [flag for flag in SMALL_FLAGS if flag != "--no-rgb"] + ["--rgb"]
    command = [sys.executable, "-m", "lift3dvla.cli", "collect", "--episodes", str(episodes), "--out", str(out), *flags]
    path = store_path(out, "reach")
    mid_write = _kill_mid_write(command, path, episodes)

    interrupted = DemoStore.open(path, allow_incomplete=True)
    assert 1 <= interrupted.num_episodes < episodes
    if mid_write:  # the killed write left frames past the last commit; readers do not see them
        assert interrupted.array("point_cloud").shape[0] > interrupted.num_frames
    with pytest.raises(IncompleteStoreError, match="Resume it by rerunning the same command: lift3dvla collect"):
        DemoStore.open(path)

    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    store = DemoStore.open(path)
    assert_whole(store, episodes)
    assert store.episode_seeds.tolist() == list(range(episodes))
    # Interrupted and resumed, the store holds what an uninterrupted collection with the seed holds.
    for name in ("point_cloud", "env_state"):
        np.testing.assert_array_equal(store.read(name, slice(0, small_store.num_frames)), small_store.read(name, slice(None)), err_msg=name)


def drain_zarr_writes() -> None:
    """Wait for the writes zarr's event loop still has in flight. Killed, raised in one write, stops the
    creation but not its sibling writes (a real kill stops those too); one landing in the leftover while
    the rerun's create removes it failed that create with ContainsGroupError, now and then."""
    import asyncio

    from zarr.core.sync import sync

    async def others() -> None:
        await asyncio.gather(*(task for task in asyncio.all_tasks() if task is not asyncio.current_task()), return_exceptions=True)

    sync(others())


def test_a_store_is_whole_or_absent_whenever_its_creation_is_killed(small_store, tmp_path, monkeypatch):
    from lift3dvla.data import store as store_module
    from lift3dvla.data.store import creating_path

    class Killed(BaseException):  # not an Exception: no handler of ours catches it, as none sees a SIGKILL
        pass

    real_replace = os.replace
    layout, attrs = small_store.layout, dict(small_store.attrs)
    moment = 0
    while True:  # die at the 1st, 2nd, ... file write of a creation (zarr writes each through os.replace)
        moment += 1
        calls = []

        def replace(src, dst, *args, **kwargs):
            calls.append(src)
            if len(calls) == moment:
                raise Killed
            return real_replace(src, dst, *args, **kwargs)

        out = tmp_path / f"moment{moment}"
        path = store_path(out, "reach")
        monkeypatch.setattr(store_module.os, "replace", replace)
        try:
            DemoStore.create(path, layout, attrs)
            finished = True
        except Killed:
            finished = False
            drain_zarr_writes()
        monkeypatch.undo()
        if finished:
            break
        assert not path.exists(), f"a kill at write {moment} left a partial store"
        check_output_dir(small_config(out))  # the leftover is not taken for a foreign entry
        DemoStore.create(path, layout, attrs)  # what the rerun does
        assert DemoStore.open(path, mode="r+").num_episodes == 0 and not creating_path(path).exists()
    assert moment > 5  # every array's metadata and the final rename were each a moment

    # End to end: killed just before the rename, the rerun of collect gives the uninterrupted store.
    out = tmp_path / "collect"
    path = store_path(out, "reach")

    def killed_at_rename(src, dst, *args, **kwargs):
        if Path(src) == creating_path(path):
            raise Killed
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(store_module.os, "replace", killed_at_rename)
    with pytest.raises(Killed):
        collect(small_config(out))
    monkeypatch.undo()
    assert not path.exists() and creating_path(path).is_dir()
    collect(small_config(out))
    store = DemoStore.open(path)
    assert_whole(store, small_store.num_episodes)
    np.testing.assert_array_equal(store.read("point_cloud", slice(None)), small_store.read("point_cloud", slice(None)))


@pytest.mark.slow
def test_sigkill_in_the_first_milliseconds_of_a_store_then_rerun_succeeds(small_store, tmp_path):
    command = [sys.executable, "-m", "lift3dvla.cli", "collect", "--episodes", "3", *SMALL_FLAGS]
    rng = np.random.default_rng(0)
    for attempt in range(4):
        out = tmp_path / f"out{attempt}"
        process = subprocess.Popen([*command, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out.is_dir() and set(out.iterdir()) - {lock_path(store_path(out, "reach"))}):
            # the store's first byte (the writer lock beside it comes first)
            time.sleep(0.001)
        time.sleep(float(rng.uniform(0.0, 0.02)))
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        rerun = subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert rerun.returncode == 0, rerun.stderr[-2000:]
        np.testing.assert_array_equal(DemoStore.open(store_path(out, "reach")).read("point_cloud", slice(None)),
                                      small_store.read("point_cloud", slice(None)))


def test_uncommitted_tail_is_invisible_then_truncated(small_store_dir, tmp_path):
    path = copy_store(store_path(small_store_dir, "reach"), tmp_path)
    store = DemoStore.open(path, mode="r+")
    frames = store.num_frames
    for name in store.array_names:  # a writer killed after appending frames, before its commit
        array = store.array(name)
        array.resize((frames + 7, *array.shape[1:]))
    reader = DemoStore.open(path)
    assert reader.num_frames == frames and reader.num_episodes == 3
    writer = DemoStore.open(path, mode="r+")
    assert all(writer.array(name).shape[0] == frames for name in writer.array_names)


def test_truncated_store_is_detected_and_repaired(small_store_dir, tmp_path):
    path = copy_store(store_path(small_store_dir, "reach"), tmp_path)
    store = DemoStore.open(path)
    chunk = store.array("point_cloud").chunks[0]
    last_chunk = (store.num_frames - 1) // chunk
    (path / "data" / "point_cloud" / f"{last_chunk}.0.0").unlink()  # e.g. an interrupted copy
    with pytest.raises(CorruptStoreError, match=r"data/point_cloud holds \d+ whole frames.*--repair"):
        DemoStore.open(path)
    with pytest.raises(CorruptStoreError):
        collect(small_config(tmp_path))  # refuses before any work without --repair
    assert cli(["collect", "--episodes", "3", "--out", str(tmp_path), "--repair", *SMALL_FLAGS]) == 0
    assert_whole(DemoStore.open(path), 3)


# 4 reach episodes under a 50-step limit: seeds 1 and 4 need longer and are rejected, so the episodes'
# seeds (0, 2, 3, 5) are not their indices, and a repair that numbered seeds by episode would show.
REPAIR = {"episodes": 4, "max_steps": 50}
REPAIR_FLAGS = [*SMALL_FLAGS, "--episodes", "4", "--max-steps", "50"]


@pytest.fixture(scope="module")
def uninterrupted_dir(tmp_path_factory):
    """The store a repair must give back: collected in one uninterrupted run with the ``REPAIR`` config."""
    out = tmp_path_factory.mktemp("uninterrupted")
    collect(small_config(out, **REPAIR))
    store = DemoStore.open(store_path(out, "reach"))
    assert store.episode_seeds.tolist() == [0, 2, 3, 5] and store.attrs["attempts"] == 6  # the premise above
    return out


def assert_same_as_uninterrupted(path: Path, uninterrupted_dir: Path) -> None:
    """The store at ``path`` holds what the uninterrupted collection holds: seeds, meta rows and every
    array, bitwise (a seed fixes a MetaWorld episode exactly, and FPS is deterministic, so no tolerance)."""
    store, reference = DemoStore.open(path), DemoStore.open(store_path(uninterrupted_dir, "reach"))
    assert store.episode_seeds.tolist() == reference.episode_seeds.tolist()
    assert store.episode_ends.tolist() == reference.episode_ends.tolist()
    assert store.success_steps.tolist() == reference.success_steps.tolist()
    assert store.array_names == reference.array_names
    for name in reference.array_names:
        np.testing.assert_array_equal(store.read(name, slice(None)), reference.read(name, slice(None)), err_msg=name)
    assert store.attrs["attempts"] == reference.attrs["attempts"] and store.status == "complete"


def files(path: Path) -> dict[str, bytes]:
    return {str(file.relative_to(path)): file.read_bytes() for file in sorted(path.rglob("*")) if file.is_file()}


def recorded_seeds(monkeypatch) -> list[int]:
    """The seeds collection records demonstrations from, from now on."""
    from lift3dvla.data import collect as collect_module

    seeds, real = [], collect_module.record_demonstration

    def record(env, policy, seed, **kwargs):
        seeds.append(seed)
        return real(env, policy, seed=seed, **kwargs)

    monkeypatch.setattr(collect_module, "record_demonstration", record)
    return seeds


def delete_chunk_of_episode_1(path: Path) -> int:
    """Delete a point_cloud chunk that holds frames of episode 1 (seed 2) only; returns its frame count."""
    store = DemoStore.open(path)
    span, per_chunk = store.episode_slice(1), store.array("point_cloud").chunks[0]
    row = span.start // per_chunk + 1
    assert span.start <= row * per_chunk and (row + 1) * per_chunk <= span.stop
    (path / "data" / "point_cloud" / f"{row}.0.0").unlink()
    return span.stop - span.start


def test_repair_keeps_intact_episodes_and_records_the_damaged_one_from_its_seed(uninterrupted_dir, tmp_path, monkeypatch):
    path = copy_store(store_path(uninterrupted_dir, "reach"), tmp_path)
    frames = delete_chunk_of_episode_1(path)
    seeds = recorded_seeds(monkeypatch)
    [report] = collect(small_config(tmp_path, **REPAIR), repair=True)
    assert_same_as_uninterrupted(path, uninterrupted_dir)
    assert seeds == [2]  # only the damaged episode was simulated, from its own seed
    assert report.repair == RepairReport(intact_seeds=(0, 3, 5), recorded_seeds=(2,), rejected=0, frames=frames)
    # The store's counts: 4 kept of 6 attempts, the 2 rejected being seeds 1 and 4 of the collection.
    assert (report.kept, report.attempts, report.rejected, report.frames) == (4, 6, 2, frames)
    assert sorted(entry.name for entry in tmp_path.iterdir()) == [".reach.zarr.lock", "reach.zarr"]  # no copy or set-aside store left


def test_repair_searches_lost_seeds_in_an_unreadable_chunk(uninterrupted_dir, tmp_path, monkeypatch):
    path = copy_store(store_path(uninterrupted_dir, "reach"), tmp_path)
    (path / "meta" / "episode_seed" / "0").write_bytes(b"not a blosc chunk")  # every episode's seed is lost
    seeds = recorded_seeds(monkeypatch)
    [report] = collect(small_config(tmp_path, **REPAIR), repair=True)
    assert_same_as_uninterrupted(path, uninterrupted_dir)
    # Each episode is the first success after its predecessor's seed, up to the next recorded seed or
    # the store's attempts: seeds 1 and 4 fail again, and are the repair's only rejections.
    assert seeds == [0, 1, 2, 3, 4, 5]
    assert (report.repair.intact_seeds, report.repair.recorded_seeds, report.repair.rejected) == ((), (0, 2, 3, 5), 2)
    assert (report.kept, report.attempts, report.rejected) == (4, 6, 2)


def test_repair_of_an_undamaged_store_changes_nothing(uninterrupted_dir, tmp_path, capsys, monkeypatch):
    path = copy_store(store_path(uninterrupted_dir, "reach"), tmp_path)
    before = files(path)
    seeds = recorded_seeds(monkeypatch)
    assert cli(["collect", "--out", str(tmp_path), "--repair", *REPAIR_FLAGS]) == 0
    after = files(path)
    # Only the recorded command changes, as on any rerun: it names this --out, not the copied store's.
    attrs_before, attrs_after = json.loads(before.pop(".zattrs")), json.loads(after.pop(".zattrs"))
    assert attrs_after["collection"].pop("command") == small_config(tmp_path, **REPAIR).command("reach")
    attrs_before["collection"].pop("command")
    assert attrs_after == attrs_before and after == before and seeds == []
    assert "4/4 episodes, 2 rejected of 6 attempts, nothing new to record" in capsys.readouterr().out
    assert sorted(entry.name for entry in tmp_path.iterdir()) == [".reach.zarr.lock", "reach.zarr"]


@pytest.mark.parametrize("moment", ["copying", "setting aside", "moving in", "deleting"])
def test_a_killed_repair_loses_nothing_and_its_rerun_gives_the_uninterrupted_store(uninterrupted_dir, tmp_path, monkeypatch, moment):
    """Killed while the copy fills, at either rename of the swap, or while the damaged store is deleted."""
    from lift3dvla.data import repair as repair_module

    class Killed(BaseException):  # not an Exception: no handler of ours catches it, as none sees a SIGKILL
        pass

    path = copy_store(store_path(uninterrupted_dir, "reach"), tmp_path)
    delete_chunk_of_episode_1(path)
    damaged, copy, replaced = files(path), repairing_path(path), replaced_path(path)
    real_append, real_replace, real_rmtree = DemoStore.append_episode, os.replace, shutil.rmtree

    def append(store, *args, **kwargs):
        if store.num_episodes == 2:  # the copy holds episode 0 and the recorded episode 1
            raise Killed
        real_append(store, *args, **kwargs)

    def replace(src, dst, *args, **kwargs):
        if (moment, Path(src)) in (("setting aside", path), ("moving in", copy)):
            raise Killed
        real_replace(src, dst, *args, **kwargs)

    def rmtree(target, *args, **kwargs):
        if Path(target) == replaced:
            raise Killed
        real_rmtree(target, *args, **kwargs)

    if moment == "copying":
        monkeypatch.setattr(DemoStore, "append_episode", append)
    monkeypatch.setattr(repair_module.os, "replace", replace)
    if moment == "deleting":
        monkeypatch.setattr(repair_module.shutil, "rmtree", rmtree)
    with pytest.raises(Killed):
        collect(small_config(tmp_path, **REPAIR), repair=True)
    monkeypatch.undo()

    # Nothing intact is lost: the damaged store is untouched, at its place or set aside, until the copy holds everything.
    if moment in ("copying", "setting aside"):
        assert files(path) == damaged and copy.is_dir()
    elif moment == "moving in":
        assert not path.exists() and files(replaced) == damaged and DemoStore.open(copy).num_episodes == 4
    else:
        assert_same_as_uninterrupted(path, uninterrupted_dir)
        assert files(replaced) == damaged
    check_output_dir(small_config(tmp_path, **REPAIR), repair=True)  # the leftovers are not taken for foreign entries

    # The rerun: --repair continues the copy (no episode recorded twice); once swapped, a plain rerun finishes.
    seeds = recorded_seeds(monkeypatch)
    swapped = moment in ("moving in", "deleting")
    collect(small_config(tmp_path, **REPAIR), repair=not swapped)
    assert_same_as_uninterrupted(path, uninterrupted_dir)
    assert seeds == [] and sorted(entry.name for entry in tmp_path.iterdir()) == [".reach.zarr.lock", "reach.zarr"]


def test_a_store_that_cannot_be_repaired_gets_one_line_naming_it(small_store_dir, tmp_path, capsys):
    path = copy_store(store_path(small_store_dir, "reach"), tmp_path)
    attrs = json.loads((path / ".zattrs").read_text())
    del attrs["layout"]  # the arrays' shapes are unknown
    (path / ".zattrs").write_text(json.dumps(attrs))
    before = files(path)
    assert cli(["collect", "--episodes", "3", "--out", str(tmp_path), *SMALL_FLAGS]) == 2
    assert "--repair" in capsys.readouterr().err
    assert cli(["collect", "--episodes", "3", "--out", str(tmp_path), "--repair", *SMALL_FLAGS]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "lacks layout, so it cannot be repaired" in err[0], err
    assert files(path) == before
    (path / ".zattrs").write_text('{"format": "lift3dvla-de')  # a half-written attribute file
    with pytest.raises(CorruptStoreError, match=f"{path}: cannot read the store's metadata.*cannot be repaired"):
        repair_store(path, record=lambda first, last: None)


def test_shortened_arrays_and_bad_metadata_are_detected(small_store_dir, tmp_path):
    path = copy_store(store_path(small_store_dir, "reach"), tmp_path)
    group = zarr.open_group(str(path), mode="r+")
    group["data/action"].resize((10, 4))
    with pytest.raises(CorruptStoreError, match="data/action holds 10 whole frames"):
        DemoStore.open(path)
    (path / ".zattrs").write_text('{"format": "lift3dvla-de')  # a half-written attribute file
    with pytest.raises(CorruptStoreError, match="cannot read the store's metadata"):
        DemoStore.open(path)


def test_other_version_and_foreign_stores(small_store_dir, tmp_path):
    path = copy_store(store_path(small_store_dir, "reach"), tmp_path)
    attrs = json.loads((path / ".zattrs").read_text())
    (path / ".zattrs").write_text(json.dumps({**attrs, "format_version": 99}))
    with pytest.raises(IncompatibleStoreError, match="format version 99.*re-collect it into a new directory with: lift3dvla collect"):
        DemoStore.open(path)
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w", zarr_format=2)
    with pytest.raises(NotAStoreError, match="not a lift3dvla demonstration store"):
        DemoStore.open(tmp_path / "plain.zarr")
    with pytest.raises(NotAStoreError, match="not a zarr store"):
        DemoStore.open(tmp_path / "missing.zarr")
