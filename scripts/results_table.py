"""Markdown tables of eval.json files beside the paper's numbers (docs/results.md).

    python scripts/results_table.py runs/results/eval --tasks a,b,c            # single task: <row>-<task>.json files
    python scripts/results_table.py runs/results/vla-eval.json --multi-task    # one multi-task eval.json
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from lift3dvla.evaluation import paper


def pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f}"


# eval file prefix -> column; a column is shown when any of its files exists
SINGLE_TASK_ROWS = {
    "lift3d": "Lift3D-VLA-dagger (ours, CPU)",
    "lift3d-mean": "Lift3D-VLA-dagger, mean-pooled tokens (ours, CPU)",
    "pointnet": "PointNet (ours, CPU)",
}


def single_task(folder: Path, tasks: list[str]) -> str:
    rates = {}  # (row, task) -> success rate
    for row in SINGLE_TASK_ROWS:
        for task in tasks:
            path = folder / f"{row}-{task}.json"
            if path.exists():
                rates[row, task] = json.loads(path.read_text())["per_task"][task]["success_rate"]
    columns = [row for row in SINGLE_TASK_ROWS if any((row, task) in rates for task in tasks)]
    # a mean over some tasks only would not compare with the other columns: "-" until all are measured
    mean = lambda row: statistics.fmean(rates[row, t] for t in tasks) if all((row, t) in rates for t in tasks) else None  # noqa: E731
    paper_mean = lambda table: statistics.fmean(table[t] for t in tasks)  # noqa: E731
    lines = [
        "| task | " + " | ".join(SINGLE_TASK_ROWS[c] for c in columns) + " | Lift3D-VLA-dagger (paper) | PointNet (paper) |",
        "|---" * (len(columns) + 3) + "|",
    ]
    for task in tasks:
        ours = " | ".join(pct(rates.get((c, task))) for c in columns)
        lines.append(f"| {task} | {ours} | {paper.SINGLE_TASK[task]:.0f} | {paper.POINTNET[task]:.0f} |")
    ours = " | ".join(f"**{pct(mean(c))}**" for c in columns)
    lines.append(f"| **mean** | {ours} | **{paper_mean(paper.SINGLE_TASK):.1f}** | **{paper_mean(paper.POINTNET):.1f}** |")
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
