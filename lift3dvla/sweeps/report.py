"""A finished (or running) sweep as one row per grid point: mean and std of the objective across
seeds, beside the paper's number for that point (from the sweep file's ``paper`` mapping, in %)."""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

import optuna
from optuna.trial import TrialState

from lift3dvla.sweeps.spec import Param, SweepError, grid_params, point_label

COLUMNS = ("sweep", "point", "params", "n_seeds", "mean", "std", "paper", "pruned", "failed", "metric")


def load_study(name: str, storage: str) -> optuna.Study:
    from lift3dvla.sweeps.storage import open_storage, redact

    backend = open_storage(storage, create=False)
    names = [s.study_name for s in optuna.get_all_study_summaries(backend, include_best_trial=False)]
    if name not in names:
        raise SweepError(f"no study {name!r} in {redact(storage)}; it has: {', '.join(names) or '(none)'}")
    return optuna.load_study(study_name=name, storage=backend)


def summarize(study: optuna.Study) -> list[dict]:
    """One row per point, in the sweep's grid order (then any other sampled points)."""
    definition = study.user_attrs.get("definition", {})
    paper = study.user_attrs.get("paper", {})
    grid = [Param(**p) for p in definition.get("space", [])]
    trials: dict[str, list[optuna.trial.FrozenTrial]] = {}
    params: dict[str, dict] = {}
    for t in study.get_trials(deepcopy=False):
        label = t.user_attrs.get("point")
        if label is not None:
            trials.setdefault(label, []).append(t)
            params.setdefault(label, {k: v for k, v in t.params.items() if k != "seed"})
    labels = [point_label(p) for p in grid_params(grid)]
    order = [p for p in labels if p in trials] + [p for p in trials if p not in labels]
    rows = []
    for label in order:
        values = [t.value for t in trials[label] if t.state == TrialState.COMPLETE]
        rows.append({
            "sweep": study.study_name, "point": label, "params": json.dumps(params[label], sort_keys=True),
            "n_seeds": len(values), "mean": statistics.fmean(values) if values else "",
            "std": statistics.stdev(values) if len(values) > 1 else (0.0 if values else ""),
            "paper": paper.get(label, ""), "pruned": sum(t.state == TrialState.PRUNED for t in trials[label]),
            "failed": sum(t.state == TrialState.FAIL for t in trials[label]), "metric": definition.get("metric", ""),
        })
    return rows


def write_csv(rows: list[dict], path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def format_table(rows: list[dict]) -> str:
    def cell(column: str, v) -> str:
        return f"{v:.3f}" if isinstance(v, float) and column in ("mean", "std") else str(v)

    shown = ("point", "n_seeds", "mean", "std", "paper", "pruned", "failed")
    table = [shown] + [tuple(cell(c, r[c]) for c in shown) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(shown))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in table)
