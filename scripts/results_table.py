"""Markdown tables of eval.json files beside the paper's numbers (docs/results.md).

    python scripts/results_table.py runs/results/eval --tasks a,b,c            # single task: lift3d-T.json, pointnet-T.json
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


def single_task(folder: Path, tasks: list[str]) -> str:
    rows, ours, base = [], [], []
    for task in tasks:
        runs = {}
        for row in ("lift3d", "pointnet"):
            path = folder / f"{row}-{task}.json"
            runs[row] = json.loads(path.read_text())["per_task"][task]["success_rate"] if path.exists() else None
        ours.append(runs["lift3d"]), base.append(runs["pointnet"])
        rows.append(f"| {task} | {pct(runs['lift3d'])} | {pct(runs['pointnet'])} | {paper.SINGLE_TASK[task]:.0f} | {paper.POINTNET[task]:.0f} |")
    mean = lambda xs: None if None in xs else statistics.fmean(xs)  # noqa: E731
    paper_mean = lambda table: statistics.fmean(table[t] for t in tasks)  # noqa: E731
    rows.append(f"| **mean** | **{pct(mean(ours))}** | **{pct(mean(base))}** | **{paper_mean(paper.SINGLE_TASK):.1f}** | "
                f"**{paper_mean(paper.POINTNET):.1f}** |")
    head = "| task | Lift3D-VLA-dagger (ours, CPU) | PointNet (ours, CPU) | Lift3D-VLA-dagger (paper) | PointNet (paper) |\n|---|---|---|---|---|"
    return "\n".join([head, *rows])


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
