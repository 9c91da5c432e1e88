"""The probe table of docs/results.md from the probe JSONs of scripts/results_representation.sh.

    python scripts/results_probe_table.py docs/results/representation

One row per ``probe-<row>.json`` (``pointnet-<task>`` files are merged into one ``pointnet`` row, each
probed on its own task), per feature: the held-out R^2 of hand, object and goal (mean over x, y, z and
the tasks; axes that barely vary are left out), and per task.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ORDER = ("before", "fresh-outside-axis", "fresh-consistent-axis", "fresh-consistent-oriented", "gcmae", "pointnet")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory")
    args = parser.parse_args()
    rows: dict[str, dict] = {}
    for path in sorted(Path(args.directory).glob("probe-*.json")):
        name = path.stem.removeprefix("probe-")
        report = json.loads(path.read_text())
        row = "pointnet" if name.startswith("pointnet-") else name
        rows.setdefault(row, {}).update(report["r2"])
    targets = ("hand", "object", "goal")
    tasks = sorted({task for row in rows.values() for task in row})
    print("| row | feature | " + " | ".join(targets) + " | " + " | ".join(f"{t} ({task})" for task in tasks for t in targets) + " |")
    print("|---|---|" + "---|" * (len(targets) * (1 + len(tasks))))
    for row in sorted(rows, key=lambda r: ORDER.index(r) if r in ORDER else len(ORDER)):
        features = [f for f in ("mean", "pooled", "max", "mean_max") if any(f in r for r in rows[row].values())]
        for feature in features:  # probes written before max and mean_max existed have the first two only
            per_task = {task: rows[row][task][feature] for task in tasks if feature in rows[row].get(task, {})}

            def mean(values) -> str:
                finite = [v for v in values if v is not None and np.isfinite(v)]
                return f"{np.mean(finite):.3f}" if finite else "-"

            overall = [mean([v for axes in per_task.values() for v in axes[t]]) for t in targets]
            split = [mean(per_task[task][t]) if task in per_task else "" for task in tasks for t in targets]
            print(f"| {row} | {feature} | " + " | ".join(overall) + " | " + " | ".join(split) + " |")


if __name__ == "__main__":
    main()
