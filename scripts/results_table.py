"""Markdown tables of eval.json files beside the paper's numbers (docs/results.md).

    python scripts/results_table.py docs/results/single-task --tasks a,b --prefix table-   # <prefix><row>-<task>[-s<seed>].json
    python scripts/results_table.py docs/results/stage2 --tasks shelf-place --prefix stage2- --rows pointnet,pointnet+cosine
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


# row -> column title; a column is shown when any of its files exists, or when --rows names it. Other rows
# (the stage-2 settings of scripts/results_stage2.sh) are shown by name with --rows.
SINGLE_TASK_ROWS = {
    "lift3d": "Lift3D-VLA-dagger (ours, CPU)",
    "lift3d-scratch": "Lift3D, no pretraining (ours, CPU)",
    "lift3d-mean": "Lift3D-VLA-dagger, mean-pooled tokens (ours, CPU)",
    "pointnet": "PointNet (ours, CPU)",
}


def seed_files(folder: Path, stem: str) -> dict[int, Path]:
    """Training seed -> eval file of one cell: <stem>.json is seed 0, <stem>-s<k>.json seed k."""
    files = {0: folder / f"{stem}.json"} | {int(p.stem.rsplit("-s", 1)[1]): p for p in folder.glob(f"{stem}-s*.json")
                                            if p.stem.rsplit("-s", 1)[1].isdigit()}
    return {seed: path for seed, path in sorted(files.items()) if path.exists()}


def task_counts(path: Path, task: str) -> tuple[int, int]:
    """(successes, episodes) of one task in one eval file, from its per-episode records."""
    episodes = [e for e in json.loads(path.read_text())["per_episode"] if e["task"] == task]
    return sum(bool(e["success"]) for e in episodes), len(episodes)


def single_task(folder: Path, tasks: list[str], rows: list[str] | None = None, prefix: str = "") -> str:
    shown = rows  # rows asked for are shown, measured or not; by default, those with files
    rows = rows or list(SINGLE_TASK_ROWS)
    counts = {}  # (row, task) -> [(successes, episodes) per training seed]
    for row in rows:
        for task in tasks:
            files = seed_files(folder, f"{prefix}{row}-{task}")
            if files:
                counts[row, task] = [task_counts(path, task) for path in files.values()]
    columns = shown or [row for row in rows if any((row, task) in counts for task in tasks)]
    paper_mean = lambda table: statistics.fmean(table[t] for t in tasks)  # noqa: E731

    def pooled(fits: list[tuple[int, int]]) -> str:
        text = cell(sum(s for s, _ in fits), sum(n for _, n in fits))
        if len(fits) > 1:
            text += " (fits: " + ", ".join(pct(s / n) for s, n in fits) + ")"
        return text

    def mean(row: str) -> str:
        # a mean over some tasks only would not compare with the other columns: "-" until all are measured
        if not all((row, t) in counts for t in tasks):
            return "-"
        return cell(*(sum(fit[i] for t in tasks for fit in counts[row, t]) for i in (0, 1)))

    lines = [
        "| task | " + " | ".join(SINGLE_TASK_ROWS.get(c, c) for c in columns) + " | Lift3D-VLA-dagger (paper) | PointNet (paper) |",
        "|---" * (len(columns) + 3) + "|",
    ]
    for task in tasks:
        ours = " | ".join(pooled(counts[c, task]) if (c, task) in counts else "-" for c in columns)
        lines.append(f"| {task} | {ours} | {paper.SINGLE_TASK[task]:.0f} | {paper.POINTNET[task]:.0f} |")
    ours = " | ".join(f"**{mean(c)}**" for c in columns)
    lines.append(f"| **mean** | {ours} | **{paper_mean(paper.SINGLE_TASK):.1f}** | **{paper_mean(paper.POINTNET):.1f}** |")
    lines.append("")
    lines.append("Cells: success rate (%) [Wilson 95% interval] over every rollout of the cell's eval files, one per "
                 "training seed, and each fit's own rate. The interval counts rollouts only: fits of one recipe can "
                 "differ by more than it.")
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
    parser.add_argument("--rows", help=f"comma list of rows (default: {','.join(SINGLE_TASK_ROWS)})")
    parser.add_argument("--prefix", default="", help="of the eval files' names (results_stage2.sh: stage2-)")
    parser.add_argument("--multi-task", action="store_true")
    args = parser.parse_args()
    if args.multi_task:
        print(multi_task(args.path))
    else:
        rows = args.rows.split(",") if args.rows else None
        print(single_task(args.path, args.tasks.split(","), rows, args.prefix))


if __name__ == "__main__":
    main()
