"""Validation-loss curves of policy fits side by side, from their TensorBoard runs.

    python scripts/results_val_curves.py runs/policy-mlp-cpu/stage2-* --out docs/results/representation/stage2-val.csv

Prints a markdown table (one row per run: val/loss after each epoch, and the mean of the last five)
and writes the same as CSV. An existing CSV keeps its rows of other runs (a run given again replaces its
row), so scoring a few new fits does not drop the curves of fits whose event files are gone.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def val_curve(run: Path) -> list[float]:
    values: dict[int, float] = {}
    for events_file in sorted(run.glob("events.out.tfevents.*")):  # a resumed fit writes several files
        events = EventAccumulator(str(events_file), size_guidance={"scalars": 0}).Reload()
        if "val/loss" in events.Tags()["scalars"]:
            values.update({e.step: e.value for e in events.Scalars("val/loss")})
    return [values[step] for step in sorted(values)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (TensorBoard event files)")
    parser.add_argument("--out", type=Path, help="CSV file to write")
    args = parser.parse_args()
    curves = {run.name: val_curve(run) for run in args.runs}
    curves = {name: curve for name, curve in curves.items() if curve}
    if not curves:
        raise SystemExit(f"none of {', '.join(map(str, args.runs))} has val/loss")
    epochs = max(map(len, curves.values()))
    header = ["run", *(f"epoch {i + 1}" for i in range(epochs)), "mean of last 5"]
    rows = [[name, *(f"{v:.4f}" for v in curve), *[""] * (epochs - len(curve)), f"{statistics.fmean(curve[-5:]):.4f}"]
            for name, curve in curves.items()]
    print("| " + " | ".join(header) + " |\n" + "|---" * len(header) + "|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    if args.out:
        write_merged(args.out, header, rows)


def write_merged(path: Path, header: list[str], rows: list[list[str]]) -> None:
    """Write ``rows`` to the CSV at ``path`` after the rows it already holds for other runs; atomic."""
    kept: list[list[str]] = []
    if path.exists():
        with open(path, newline="") as f:
            old_header, *old_rows = list(csv.reader(f)) or [[]]
        new_runs = {row[0] for row in rows}
        kept = [row for row in old_rows if row and row[0] not in new_runs]
        if len(old_header) > len(header):
            header = old_header

    def pad(row: list[str]) -> list[str]:  # to the header's epochs; the last column is the mean
        return [*row[:-1], *[""] * (len(header) - len(row)), row[-1]]

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([header, *map(pad, kept + rows)])
    tmp.replace(path)


if __name__ == "__main__":
    main()
