"""Success-rate intervals (the Wilson score interval against a brute-force inversion of its test and hand
computation), the results table built from eval files, and the results script's checks."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lift3dvla.evaluation import EpisodeResult, summarize, wilson_interval

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("successes,trials", [(0, 50), (3, 50), (25, 50), (49, 50), (50, 50), (1, 1), (7, 20)])
def test_wilson_interval_is_the_set_of_rates_its_score_test_accepts(successes, trials):
    grid = np.linspace(0, 1, 200_001)
    rate = successes / trials
    accepted = grid[np.abs(rate - grid) <= 1.96 * np.sqrt(grid * (1 - grid) / trials)]
    low, high = wilson_interval(successes, trials)
    assert low == pytest.approx(accepted.min(), abs=1e-5) and high == pytest.approx(accepted.max(), abs=1e-5)
    assert low <= rate <= high


def test_wilson_interval_narrows_with_more_trials_and_refuses_nonsense():
    assert np.diff(wilson_interval(30, 50)) > np.diff(wilson_interval(300, 500))
    for successes, trials in [(3, 0), (-1, 5), (6, 5)]:
        with pytest.raises(ValueError, match="successes"):
            wilson_interval(successes, trials)


def test_summarize_reports_successes_and_their_interval_per_task():
    results = [EpisodeResult("reach", 100_000 + i, i < 3, None, 0.0, 10) for i in range(10)]
    row = summarize(results, [0], 10)["per_task"]["reach"]
    assert row["successes"] == 3 and row["episodes"] == 10
    assert row["wilson_95"] == pytest.approx(list(wilson_interval(3, 10)))


def test_wilson_interval_matches_hand_computed_values():
    # z = 1.96: 0/50 -> [0, z^2 / (n + z^2)]; 25/50 -> 0.5 -/+ z sqrt(1/(4n) + z^2/(4n^2)) / (1 + z^2/n)
    assert wilson_interval(0, 50) == pytest.approx((0.0, 0.07135), abs=5e-5)
    assert wilson_interval(25, 50) == pytest.approx((0.36644, 0.63356), abs=5e-5)
    assert wilson_interval(50, 50) == pytest.approx((0.92865, 1.0), abs=5e-5)


def test_results_table_pools_the_fits_of_each_cell(tmp_path):
    """Two rows, two tasks, one cell with two training seeds: each cell is the pooled rate with its
    interval (and each fit's rate), the mean row pools every rollout of the row, a missing cell is "-"."""
    spec = importlib.util.spec_from_file_location("results_table", ROOT / "scripts" / "results_table.py")
    results_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results_table)

    def write(name: str, task: str, successes: int, episodes: int = 10) -> None:
        records = [{"task": task, "success": i < successes} for i in range(episodes)]
        (tmp_path / f"{name}.json").write_text(json.dumps({"per_episode": records}))

    write("t-lift3d-reach", "reach", 5)
    write("t-lift3d-reach-s1", "reach", 3)
    write("t-lift3d-shelf-place", "shelf-place", 10)
    write("t-pointnet-reach", "reach", 0)
    write("lift3d-reach", "reach", 10)  # another prefix: not read
    table = results_table.single_task(tmp_path, ["reach", "shelf-place"], prefix="t-")
    lines = {line.split(" | ")[0]: line.split(" | ")[1:3] for line in table.splitlines() if line.startswith("| ")}
    assert lines["| task"] == ["Lift3D-VLA-dagger (ours, CPU)", "PointNet (ours, CPU)"]
    assert lines["| reach"] == ["40 [22, 61] (fits: 50, 30)", "0 [0, 28]"]
    assert lines["| shelf-place"] == ["100 [72, 100]", "-"]
    assert lines["| **mean**"] == ["**60 [42, 75]**", "**-**"]  # 18/30


@pytest.mark.parametrize("env,phrase", [
    ({"RESULTS_TASKS": "hand-insert,nosuch"}, "RESULTS_TASKS: unknown task 'nosuch'"),
    ({"RESULTS_ROWS": "pointnet,lift3d-huge"}, "RESULTS_ROWS: unknown row 'lift3d-huge'"),
    ({"RESULTS_ROWS": "pointnet+fast"}, "RESULTS_ROWS: unknown modifier '+fast'"),
    ({"RESULTS_ROWS": "pointnet+ep0"}, "'+ep0' in 'pointnet+ep0': +ep takes a positive count of epochs"),
    ({"RESULTS_SEEDS": "0,x"}, "'x' is not a non-negative integer"),
    ({"RESULTS_EVAL_SEEDS": "1,3"}, "RESULTS_EVAL_SEEDS: seed 3 chose stage-2 settings"),
    ({"RESULTS_EPISODES": "0"}, "RESULTS_EPISODES: '0' is not a positive integer"),
    ({"DATA_DIR": "runs/data/paper13", "RESULTS_EPISODES": "50"}, "RESULTS_EPISODES: runs/data/paper13 holds the stage-1"),
])
def test_results_script_refuses_bad_values_before_any_work(env, phrase, tmp_path):
    """scripts/results_single_task.sh checks its settings before collecting or fitting anything."""
    run = subprocess.run(["bash", str(ROOT / "scripts" / "results_single_task.sh")], capture_output=True, text=True,
                         env={**os.environ, "PYTHON": sys.executable, "DATA_DIR": str(tmp_path / "data"), **env}, timeout=120)
    assert run.returncode == 2 and phrase in run.stderr, run.stderr
    assert not (tmp_path / "data").exists()  # nothing collected
