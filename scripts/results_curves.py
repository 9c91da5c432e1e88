"""GC-MAE validation curves beside their trivial references, and the feature probe, from a run's TensorBoard.

    python scripts/results_curves.py runs/gcmae-cpu/paper13 --out docs/results/representation/gcmae-curves

Writes OUT.png (two panels: the losses against their references; probe R^2) and OUT.csv (one row per
validation step) and prints the markdown table of the same numbers.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

LOSSES = ("val/static", "val/static_reference", "val/dynamic", "val/dynamic_copy_reference")
PROBES = ("probe/mean/hand", "probe/mean/object", "probe/mean/goal", "probe/pooled/hand", "probe/pooled/object", "probe/pooled/goal")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run directory holding TensorBoard event files")
    parser.add_argument("--out", required=True, help="output path without suffix (.png and .csv are written)")
    args = parser.parse_args()
    events = EventAccumulator(args.run, size_guidance={"scalars": 0}).Reload()
    tags = [t for t in (*LOSSES, *PROBES) if t in events.Tags()["scalars"]]
    if not tags:
        raise SystemExit(f"{args.run} has none of {', '.join(LOSSES)}: is it a GC-MAE run?")
    series = {t: {e.step: e.value for e in events.Scalars(t)} for t in tags}
    steps = sorted(set().union(*series.values()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", *tags])
        for step in steps:
            writer.writerow([step, *(series[t].get(step, "") for t in tags)])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (losses, probes) = plt.subplots(1, 2, figsize=(11, 4))
    for tag, style in zip(LOSSES, ("C0-", "C0--", "C1-", "C1--")):
        if tag in series:
            losses.plot(list(series[tag]), list(series[tag].values()), style, label=tag.removeprefix("val/"))
    losses.set(xlabel="step", ylabel="Chamfer L2 (workspace units)", title="GC-MAE against trivial predictors")
    losses.legend()
    for tag in PROBES:
        if tag in series:
            probes.plot(list(series[tag]), list(series[tag].values()), "-" if "/mean/" in tag else ":", label=tag.removeprefix("probe/"))
    probes.set(xlabel="step", ylabel="R^2, held-out episodes", title="feature probe")
    probes.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=110)

    print("| step | " + " | ".join(t.removeprefix("val/") for t in tags) + " |")
    print("|---" * (len(tags) + 1) + "|")
    for step in steps:
        cells = [f"{series[t][step]:.5f}" if t in LOSSES and step in series[t] else f"{series[t][step]:.3f}" if step in series[t] else "" for t in tags]
        print(f"| {step + 1} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
