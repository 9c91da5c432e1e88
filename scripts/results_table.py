"""Markdown tables of eval.json files beside the paper's numbers (docs/results.md).

    python scripts/results_table.py runs/results/eval --tasks a,b,c            # single task: <row>-<task>.json files
    python scripts/results_table.py runs/results/vla-eval.json --multi-task    # one multi-task eval.json
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from lift3dvla.evaluation import paper, wilson_interval


def pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f}"


def cell(successes: int | None, episodes: int | None) -> str:
    """"rate [low, high]" in %: the success rate and its Wilson 95% interval."""
    if not episodes:
        return "-"
    low, high = wilson_interval(successes, episodes)
    return f"{pct(successes / episodes)} [{pct(low)}, {pct(high)}]"


# eval file prefix -> column; a column is shown when any of its files exists
SINGLE_TASK_ROWS = {
    "lift3d": "Lift3D-VLA-dagger (ours, CPU)",
    "lift3d-scratch": "Lift3D, no pretraining (ours, CPU)",
    "lift3d-mean": "Lift3D-VLA-dagger, mean-pooled tokens (ours, CPU)",
    "pointnet": "PointNet (ours, CPU)",
}


def single_task(folder: Path, tasks: list[str]) -> str:
    counts = {}  # (row, task) -> (successes, episodes), from the per-episode records
    for row in SINGLE_TASK_ROWS:
        for task in tasks:
            path = folder / f"{row}-{task}.json"
            if path.exists():
                episodes = [e for e in json.loads(path.read_text())["per_episode"] if e["task"] == task]
                counts[row, task] = (sum(bool(e["success"]) for e in episodes), len(episodes))
    columns = [row for row in SINGLE_TASK_ROWS if any((row, task) in counts for task in tasks)]
    paper_mean = lambda table: statistics.fmean(table[t] for t in tasks)  # noqa: E731

    def mean(row: str) -> str:
        # a mean over some tasks only would not compare with the other columns: "-" until all are measured
        if not all((row, t) in counts for t in tasks):
            return "-"
        successes, episodes = (sum(counts[row, t][i] for t in tasks) for i in (0, 1))
        return cell(successes, episodes)  # pooled over tasks: equal episodes per task make it the mean

    lines = [
        "| task | " + " | ".join(SINGLE_TASK_ROWS[c] for c in columns) + " | Lift3D-VLA-dagger (paper) | PointNet (paper) |",
        "|---" * (len(columns) + 3) + "|",
    ]
    for task in tasks:
        ours = " | ".join(cell(*counts.get((c, task), (None, None))) for c in columns)
        lines.append(f"| {task} | {ours} | {paper.SINGLE_TASK[task]:.0f} | {paper.POINTNET[task]:.0f} |")
    ours = " | ".join(f"**{mean(c)}**" for c in columns)
    lines.append(f"| **mean** | {ours} | **{paper_mean(paper.SINGLE_TASK):.1f}** | **{paper_mean(paper.POINTNET):.1f}** |")
    lines.append("")
    lines.append("Cells: success rate (%) [Wilson 95% interval], over every rollout of the cell's eval file.")
    return "\n".join(lines)


def multi_task(path: Path) -> str:
    report = json.loads(path.read_text())
    rows = []
    for task, row in report["per_task"].items():
        seeds = ", ".join(pct(v) for v in row["success_rate_per_seed"].values())
        rows.append(f"| {task} | {pct(row['success_rate'])} ± {pct(row['std'])} | {seeds} | {paper.MULTI_TASK[task]:.0f} |")
    tasks = list(report["per_task"])
    rows.append(f"| **mean** | **{pct(report['overall']['success_rate'])}** | | **{statistics.fmean(paper.MULTI_TASK[t] for t in tasks):.1f}** |")
    head = "| task | Lift3D-VLA (ours, CPU): mean ± std over seeds | per seed | Lift3D-VLA (paper) |\n|---|---|---|---|"
    return "\n".join([head, *rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("path", type=Path)
    parser.add_argument("--tasks", help="comma list (single-task tables)")
    parser.add_argument("--multi-task", action="store_true")
    args = parser.parse_args()
    print(multi_task(args.path) if args.multi_task else single_task(args.path, args.tasks.split(",")))


if __name__ == "__main__":
    main()
