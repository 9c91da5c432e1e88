"""A finished (or running) sweep as one row per grid point: mean, std and 95% interval of the objective
across seeds, beside the paper's number for that point (from the sweep file's ``paper`` mapping, in
%); for rollout trials also the pooled success rate of every seed's rollouts with its Wilson 95%
interval; where the trials logged the objective at step 0 too (a screening's probe of the untrained
encoder), that start and each point's gain over it (paired per seed, with its interval); and whether
the paper's ordering of the points holds, stated from the interval of their difference paired by seed
(over rollouts: from the Wilson intervals). A two-level sweep's studies say
their level, and the confirmation why each point was chosen."""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path

import optuna
from optuna.trial import TrialState

from lift3dvla.evaluation.intervals import wilson_interval
from lift3dvla.sweeps.spec import Param, SweepError, grid_params, paper_best, paper_numbers, point_label, point_stages

COLUMNS = ("sweep", "point", "params", "n_seeds", "mean", "std", "ci_low", "ci_high", "paper", "pruned", "failed", "metric",
           "successes", "episodes", "rate", "wilson_low", "wilson_high", "level", "chosen",
           "n_start", "start", "gain", "gain_low", "gain_high", "seed_values", "seed_rollouts", "seed_gains")
# The intervals a statement can compare points by: (value, low, high, count) columns of a row.
OVER = {"seeds": ("mean", "ci_low", "ci_high", "n_seeds"), "rollouts": ("rate", "wilson_low", "wilson_high", "episodes")}


def seed_interval(values: list[float], level: float = 0.95, counts: list[tuple[int, int]] | None = None) -> tuple[float, float] | None:
    """Student's t interval of the mean over seeds (None below two seeds): with three seeds its
    half-width is 2.48 standard deviations, so few seeds rank few points. Where the values are
    success rates, ``counts`` holds the (successes, episodes) of every rate in them (one a value, two
    a paired difference): the interval is then never narrower than their sampling noise
    (``rollout_half_width``)."""
    if len(values) < 2:
        return None
    from scipy.stats import norm, t

    mean, half = statistics.fmean(values), t.ppf(0.5 + level / 2, len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    if counts:
        half = max(half, rollout_half_width(counts, len(values), norm.ppf(0.5 + level / 2)))
    return mean - half, mean + half


def rollout_half_width(counts: list[tuple[int, int]], seeds: int, z: float) -> float:
    """The rollouts' own sampling noise in a mean over ``seeds`` seeds of success rates (or of their
    paired differences): z times its standard error, each rate's variance by Agresti-Caffo (one
    success and one failure added: not 0 at no or all successes). Rollouts count in whole successes,
    so seeds often tie (4x1 at 9 of 40 in seeds 0 and 1) and the values' sample variance is 0, which
    no t interval can widen: [0.225, 0.225], or "reversed" from 2 rollouts a seed."""
    def variance(successes: int, episodes: int) -> float:
        rate = (successes + 1) / (episodes + 2)
        return rate * (1 - rate) / (episodes + 2)

    return z * math.sqrt(sum(variance(*count) for count in counts)) / seeds


def per_seed(row: dict, column: str) -> dict:
    """A row's ``seed_values``, ``seed_rollouts`` or ``seed_gains`` as {seed: value} ({} where it has none)."""
    return json.loads(row.get(column) or "{}")


def paired_difference(a: dict, b: dict) -> dict | None:
    """Row ``a``'s objective minus row ``b``'s over the seeds both completed (their ``seed_values``):
    ``n``, ``seeds``, ``mean`` and the t interval (``low``, ``high``; None below two common seeds),
    where both rows hold each seed's rollouts (``seed_rollouts``) never narrower than their sampling
    noise. A seed fixes the starting weights and the data order, which every point shares: pairing
    cancels them, so a difference shows with fewer seeds than the points' own intervals need."""
    values_a, values_b = per_seed(a, "seed_values"), per_seed(b, "seed_values")
    seeds = sorted(set(values_a) & set(values_b), key=int)
    if not seeds:
        return None
    differences = [values_a[seed] - values_b[seed] for seed in seeds]
    rollouts_a, rollouts_b = per_seed(a, "seed_rollouts"), per_seed(b, "seed_rollouts")
    counts = ([tuple(rollouts[seed]) for seed in seeds for rollouts in (rollouts_a, rollouts_b)]
              if all(seed in rollouts_a and seed in rollouts_b for seed in seeds) else None)
    interval = seed_interval(differences, counts=counts)
    return {"n": len(seeds), "seeds": seeds, "mean": statistics.fmean(differences),
            "low": interval[0] if interval else None, "high": interval[1] if interval else None}


def load_study(name: str, storage: str) -> optuna.Study:
    from lift3dvla.sweeps.storage import open_storage, redact

    backend = open_storage(storage, create=False)
    names = [s.study_name for s in optuna.get_all_study_summaries(backend, include_best_trial=False)]
    if name not in names:
        raise SweepError(f"no study {name!r} in {redact(storage)}; it has: {', '.join(names) or '(none)'}")
    return optuna.load_study(study_name=name, storage=backend)


def rollout_interval(trials: list[optuna.trial.FrozenTrial]) -> dict:
    """The trials' rollouts pooled (the ``successes`` and ``episodes`` the runner records from
    eval.json): successes, episodes, rate and Wilson 95% interval; empty cells without rollouts."""
    recorded = [t for t in trials if t.state == TrialState.COMPLETE and t.user_attrs.get("episodes")]
    successes, episodes = sum(t.user_attrs["successes"] for t in recorded), sum(t.user_attrs["episodes"] for t in recorded)
    if not episodes:
        return {"successes": "", "episodes": "", "rate": "", "wilson_low": "", "wilson_high": ""}
    low, high = wilson_interval(successes, episodes)
    return {"successes": successes, "episodes": episodes, "rate": successes / episodes, "wilson_low": low, "wilson_high": high}


def start_gain(trials: list[optuna.trial.FrozenTrial], metric: str) -> dict:
    """The objective at step 0 (``<metric>@step0`` in a stage's recorded metrics), mean over the complete
    trials that logged it, and their gain over it: mean and t interval of (value - start), per seed, so
    the seeds' different starting weights cancel; ``n_start`` counts them (trials run before their
    fits logged a start have none), and each seed's own gain (``seed_gains``, JSON like ``seed_values``).
    Empty cells where no trial logged a start."""
    from lift3dvla.sweeps.stages import AT_START

    pairs = []
    for t in trials:
        if t.state != TrialState.COMPLETE:
            continue
        stages = [m for m in t.user_attrs.get("metrics", {}).values() if metric in m]
        if stages and metric + AT_START in stages[-1]:
            pairs.append((t.user_attrs.get("seed"), stages[-1][metric + AT_START], t.value))
    if not pairs:
        return {"n_start": 0, "start": "", "gain": "", "gain_low": "", "gain_high": "", "seed_gains": ""}
    gains = [value - start for _, start, value in pairs]
    interval = seed_interval(gains)
    return {"n_start": len(pairs), "start": statistics.fmean(s for _, s, _ in pairs), "gain": statistics.fmean(gains),
            "gain_low": interval[0] if interval else "", "gain_high": interval[1] if interval else "",
            "seed_gains": json.dumps({str(seed): gain for (seed, _, _), gain in zip(pairs, gains) if seed is not None})}


def machines_statement(study: optuna.Study) -> str | None:
    """Which COMPLETE trials trained in float32 on a CPU without bfloat16 (the CPU presets' ``Bf16WhereSupported``
    runs bf16-mixed elsewhere: close, not equal numbers), and how many ran before trials recorded their
    ``machine``; None where every trial is recorded and none ran in float32."""
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    machines = [t.user_attrs.get("machine") for t in complete]
    float32 = [f"{t.user_attrs.get('point')} s{t.user_attrs.get('seed')}" for t, m in zip(complete, machines)
               if m and not m["cpu_bf16"] and not m["gpu"]]
    unrecorded = sum(not m for m in machines)
    if not (float32 or unrecorded):
        return None
    return (f"machines: of {len(complete)} complete trials {len(float32)} trained in float32 on a CPU without bf16"
            + (f" ({', '.join(float32)})" if float32 else "") + f", {len(complete) - len(float32) - unrecorded} in "
            f"bf16-mixed or on a GPU, {unrecorded} not recorded (run before trials recorded their machine)")


def screening_pairs(trials: list[optuna.trial.FrozenTrial], metric: str) -> list[dict]:
    """Each complete confirmation trial with rollouts and ``metric`` recorded by its pretraining (its own
    fit, or the screening trial's it reused): point, seed, that objective, successes and episodes; not the
    trials recorded from another study's (``reused_from``), so one fit counts once when studies are pooled."""
    pairs = []
    for t in trials:
        if t.state != TrialState.COMPLETE or not t.user_attrs.get("episodes") or t.user_attrs.get("reused_from"):
            continue
        pretrain = t.user_attrs.get("metrics", {}).get("pretrain", {})
        if metric in pretrain:
            pairs.append({"point": t.user_attrs.get("point"), "seed": t.user_attrs.get("seed"), "objective": pretrain[metric],
                          "successes": t.user_attrs["successes"], "episodes": t.user_attrs["episodes"]})
    return pairs


def screening_against_rollouts(trials: list[optuna.trial.FrozenTrial], metric: str) -> dict | None:
    """Whether the screening's objective ranks encoders as their rollouts do: Spearman's rank correlation
    of ``screening_pairs``' objective and success rate, with a 95% interval (Fisher's z, Bonett and
    Wright's standard error sqrt((1 + rho^2/2) / (n - 3))); None under 4 trials, where that error is
    undefined. ``rho`` is NaN where either side is constant."""
    from scipy.stats import norm, spearmanr

    pairs = screening_pairs(trials, metric)
    if len(pairs) < 4:
        return None
    objectives, rates = [p["objective"] for p in pairs], [p["successes"] / p["episodes"] for p in pairs]
    constant = len(set(objectives)) == 1 or len(set(rates)) == 1
    rho = math.nan if constant else float(spearmanr(objectives, rates).statistic)
    low = high = math.nan
    if math.isfinite(rho):
        z, half = math.atanh(max(-0.9999, min(0.9999, rho))), norm.ppf(0.975) * math.sqrt((1 + rho**2 / 2) / (len(pairs) - 3))
        low, high = math.tanh(z - half), math.tanh(z + half)
    return {"n": len(pairs), "rho": rho, "low": low, "high": high}


def screening_statement(found: dict | None, metric: str) -> str:
    """``screening_against_rollouts`` as a statement for a report."""
    if found is None:
        return f"the screening's {metric} against the rollouts: fewer than 4 trials with both, no rank correlation yet"
    head = f"the screening's {metric} against the rollouts, over {found['n']} trials (each its own encoder): "
    if not math.isfinite(found["rho"]):
        return head + "one of the two is the same in every trial, so no ranking"
    verdict = ("they rank alike by more than the interval" if found["low"] > 0 else
               "they rank oppositely by more than the interval" if found["high"] < 0 else "not resolved, the interval holds 0")
    return head + f"Spearman {found['rho']:+.2f} [{found['low']:+.2f}, {found['high']:+.2f}]: {verdict}"


def points_not_run(study: optuna.Study) -> list[str]:
    """The grid points the study's level does not run (at a screening: the choices without pretraining,
    such as the RGB baseline), from its stored definition; they get no row, also where the paper has them."""
    definition = study.user_attrs.get("definition", {})
    if "stages" not in definition:  # a study stored before its definition held them
        return []
    grid = tuple(Param(**p) for p in definition.get("space", []))
    stages, level = tuple(definition["stages"]), definition.get("level")
    return [point_label(p) for p in grid_params(grid) if not point_stages(grid, p, stages, level)]


def summarize(study: optuna.Study) -> list[dict]:
    """One row per point that has trials or a number in the paper, and at a screening (which runs the
    whole grid) per grid point, in the sweep's grid order (then any other sampled points); not the
    points this level does not run (``points_not_run``). A point not measured yet has ``n_seeds`` 0,
    so the table shows what is still to run."""
    definition = study.user_attrs.get("definition", {})
    paper = study.user_attrs.get("paper", {})
    chosen = study.user_attrs.get("chosen", {})
    grid = [Param(**p) for p in definition.get("space", [])]
    trials: dict[str, list[optuna.trial.FrozenTrial]] = {}
    params: dict[str, dict] = {}
    for t in study.get_trials(deepcopy=False):
        label = t.user_attrs.get("point")
        if label is not None:
            trials.setdefault(label, []).append(t)
            params.setdefault(label, {k: v for k, v in t.params.items() if k != "seed"})
    not_run = set(points_not_run(study))
    grid_points = {point_label(p): p for p in grid_params(grid) if point_label(p) not in not_run}
    screening = definition.get("level") == "screening"
    order = [p for p in grid_points if screening or p in trials or p in paper] + [p for p in trials if p not in grid_points]
    order += [p for p in paper if p not in order and p not in not_run]
    rows = []
    for label in order:
        point_trials = trials.get(label, [])  # none yet for a paper point not measured
        complete = [t for t in point_trials if t.state == TrialState.COMPLETE]
        values = [t.value for t in complete]
        rollouts = {str(t.user_attrs["seed"]): [t.user_attrs["successes"], t.user_attrs["episodes"]]
                    for t in complete if "seed" in t.user_attrs and t.user_attrs.get("episodes")}
        interval = seed_interval(values, counts=[tuple(c) for c in rollouts.values()] if len(rollouts) == len(values) else None)
        rows.append({
            "sweep": study.study_name, "point": label, "params": json.dumps(params.get(label, grid_points.get(label, {})), sort_keys=True),
            "n_seeds": len(values), "mean": statistics.fmean(values) if values else "",
            "std": statistics.stdev(values) if len(values) > 1 else (0.0 if values else ""),
            "ci_low": interval[0] if interval else "", "ci_high": interval[1] if interval else "",
            "paper": paper.get(label, ""), "pruned": sum(t.state == TrialState.PRUNED for t in point_trials),
            "failed": sum(t.state == TrialState.FAIL for t in point_trials), "metric": definition.get("metric", ""),
            **rollout_interval(point_trials), "level": definition.get("level", ""), "chosen": ", ".join(chosen.get(label, [])),
            **start_gain(point_trials, definition.get("metric", "")),
            "seed_values": json.dumps({str(t.user_attrs["seed"]): t.value for t in complete if "seed" in t.user_attrs}) if complete else "",
            "seed_rollouts": json.dumps(rollouts) if rollouts else "",
        })
    return rows


def best_row(rows: list[dict], direction: str = "maximize", over: str = "seeds") -> dict | None:
    """The row with the best value (mean over seeds, or pooled rollout rate); the first in grid order on
    a tie (what a confirmation's selector picks; ``ordering_statements`` names every tied point)."""
    value, _, _, count = OVER[over]
    measured = [r for r in rows if r[count]]
    sign = 1 if direction == "maximize" else -1
    return max(measured, key=lambda r: sign * r[value]) if measured else None


def _point(row: dict, over: str = "seeds") -> str:
    value, low, high, _ = OVER[over]
    interval = f" [{row[low]:.3f}, {row[high]:.3f}]" if row[low] != "" else " (one seed, no interval)"
    return f"{row['point']} ({row[value]:.3f}{interval})"


def _measure(over: str) -> str:
    return "completed trial" if over == "seeds" else "recorded rollouts"


def _without_interval(over: str, *rows: dict) -> bool:
    """Whether ``rows`` cannot be compared: over rollouts, one lacks rollouts; over seeds, the two
    share fewer than two seeds (no interval of their paired difference)."""
    if over == "rollouts":
        return any(row[OVER[over][1]] == "" for row in rows)
    difference = paired_difference(*rows)
    return difference is None or difference["low"] is None


def _compare(better: dict, worse: dict, maximize: bool, over: str = "seeds") -> str:
    """Whether ``better`` beats ``worse`` by more than the interval: "holds", "reversed" or "not
    resolved". Over seeds the interval is that of their difference paired by seed (it excludes 0 or
    not); over rollouts their Wilson intervals must not overlap."""
    if _without_interval(over, better, worse):
        return "not resolved"
    if over == "seeds":
        difference = paired_difference(better, worse)
        above, below = (difference["low"] > 0, difference["high"] < 0) if maximize else (difference["high"] < 0, difference["low"] > 0)
        return "holds" if above else "reversed" if below else "not resolved"
    _, low, high, _ = OVER[over]
    above = lambda a, b: a[low] > b[high] if maximize else a[high] < b[low]  # noqa: E731
    return "holds" if above(better, worse) else "reversed" if above(worse, better) else "not resolved"


def _paired(a: dict, b: dict, over: str) -> str:
    """``a`` minus ``b`` paired by seed, for a statement: " (a - b paired over seeds 0, 1, 2: +0.030
    [+0.005, +0.055])"; nothing over rollouts or without common seeds."""
    difference = paired_difference(a, b) if over == "seeds" else None
    if difference is None:
        return ""
    return f" ({a['point']} - {b['point']} paired over seeds {', '.join(difference['seeds'])}: {_signed(difference)})"


def _signed(difference: dict) -> str:
    """A paired difference's mean and interval: "+0.030 [+0.005, +0.055]", or the mean alone on one seed."""
    interval = f" [{difference['low']:+.3f}, {difference['high']:+.3f}]" if difference["low"] is not None else ""
    mean = round(difference["mean"], 12) + 0.0  # a tie's rounding error prints +0.000, not -0.000
    return f"{mean:+.3f}{interval}"


def ordering_statements(rows: list[dict], direction: str = "maximize", over: str = "seeds") -> list[str]:
    """Plain statements of whether the paper's ordering holds on these rows, from their 95% intervals
    (``over``: "seeds", the t interval of the mean over seeds, or "rollouts", the Wilson interval of
    the pooled rollouts): the paper's best point against ours, the paper's best against its worst
    (where it gives numbers; where it names only its best, against each other point) and each step of
    the paper's ranking between measured neighbours, each over the paper's whole mapping: a paper point
    not measured yet is named as such, never replaced by the best measured one. The paper's numbers are
    success rates: higher is better whatever our objective's direction. A point whose paper entry is
    text ("best") is its best point."""
    _, _, _, count = OVER[over]
    measured = [r for r in rows if r[count]]
    if not measured:
        return ["no point has a completed trial yet" if over == "seeds" else "no point has recorded rollouts"]
    maximize = direction == "maximize"
    ours = best_row(measured, direction, over)
    papers = {r["point"]: r["paper"] for r in rows if r["paper"] != ""}
    numeric = paper_numbers(papers)
    by_label = {r["point"]: r for r in measured}
    paper_point = paper_best(papers)
    # Whole successes tie often (43/100 at two points): a tie is said, and where the paper's best is
    # among the tied points it is the one compared, so the report never ranks one tied point above another.
    value = OVER[over][0]
    tied = [r for r in measured if math.isclose(r[value], ours[value], rel_tol=1e-9, abs_tol=1e-12)]
    if paper_point in by_label and by_label[paper_point] in tied:
        ours = by_label[paper_point]
    others_tied = [r for r in tied if r is not ours]
    statements = [f"our best point: {_point(ours, over)}"
                  + (f", tied with {', '.join(_point(r, over) for r in others_tied)}" if others_tied else "")]
    if over == "seeds" and ours["gain"] != "":
        interval = f" [{ours['gain_low']:+.3f}, {ours['gain_high']:+.3f}]" if ours["gain_low"] != "" else " (one seed, no interval)"
        beats = [r["point"] for r in measured if r["gain_low"] != "" and (r["gain_low"] > 0 if maximize else r["gain_high"] < 0)]
        statements.append(f"our best point against the start (the objective at step 0, before training): {ours['gain']:+.3f}"
                          f"{interval}; points better than their start by more than the interval: {', '.join(beats) or 'none'}")
    if paper_point is None:
        return statements + ["the paper gives no number for a measured point: no ordering to check"]
    worst = min(numeric, key=numeric.get) if len(numeric) >= 2 else None
    if paper_point not in by_label:
        statements.append(f"the paper's best point {paper_point} has no {_measure(over)} yet: it is not compared with ours")
    else:
        best = by_label[paper_point]
        if best is ours:
            statements.append(f"the paper's best point {_point(best, over)} is our best too"
                              + (f", tied with {', '.join(r['point'] for r in others_tied)}" if others_tied else ""))
        elif _compare(ours, best, maximize, over) == "holds":
            statements.append(f"the paper's best point {_point(best, over)} is below our best {_point(ours, over)} by more than "
                              f"the interval{_paired(ours, best, over)}: the paper's ordering does not hold")
        elif _without_interval(over, best, ours):
            statements.append(f"the paper's best point {_point(best, over)} is below our best {_point(ours, over)}, without "
                              f"intervals to compare{_paired(ours, best, over)}: not resolved against the paper")
        else:  # not resolved; where the two have different seeds, the paired difference shown may even favour the paper's
            # "within" only where its value lies inside our best's interval; otherwise, over rollouts the
            # intervals overlap, over seeds the paired difference holds 0
            value, low, high, _ = OVER[over]
            where = (f"within the interval of our best {_point(ours, over)}" if ours[low] <= best[value] <= ours[high]
                     else f"below our best {_point(ours, over)}, not by more than the interval")
            statements.append(f"the paper's best point {_point(best, over)} is {where}"
                              f"{_paired(ours, best, over)}: not resolved against the paper")
        others = [r for r in measured if r is not best]
        if worst is None and others:  # the paper ranks only its best: that it beats each other point is its whole ordering
            statements.append(_best_against_the_rest(best, others, maximize, over))
        elif worst is not None:
            if worst not in by_label:
                statements.append(f"the paper's worst point {worst} has no {_measure(over)} yet: "
                                  f"{paper_point} against it is not checked")
            else:
                statements.append(_paper_pair(best, by_label[worst], numeric, maximize, over))
    # Each step of the paper's ranking between measured neighbours (the best-worst pair is stated above).
    ranked = sorted((label for label in numeric if label in by_label), key=numeric.get)
    statements += [f"step of the paper's order: {_paper_pair(by_label[higher], by_label[lower], numeric, maximize, over)}"
                   for lower, higher in zip(ranked, ranked[1:])
                   if numeric[higher] > numeric[lower] and (higher, lower) != (paper_point, worst)]
    return statements


def _best_against_the_rest(best: dict, others: list[dict], maximize: bool, over: str) -> str:
    """The paper's best point against each other measured point, grouped by outcome: over seeds with
    the best minus that point paired by seed, over rollouts with that point's pooled rate."""
    def entry(row: dict) -> str:
        if over == "rollouts":
            return _point(row, over)
        difference = paired_difference(best, row)
        if difference is None:
            return f"{row['point']} (no common seed)"
        return f"{row['point']} ({_signed(difference)} over seeds {', '.join(difference['seeds'])})"

    outcomes = {"holds": [], "not resolved": [], "reversed": []}
    for row in others:
        outcomes[_compare(best, row, maximize, over)].append(entry(row))
    named = {"holds": "holds (better by more than the interval)", "not resolved": "not resolved",
             "reversed": "reversed (worse by more than the interval)"}
    measure = f"{best['point']} minus it paired by seed" if over == "seeds" else "its pooled rate"
    return (f"the paper's best point {best['point']} against each other measured point ({measure}; the paper ranks no "
            "other): " + "; ".join(f"{named[outcome]} against {', '.join(rows)}" for outcome, rows in outcomes.items() if rows))


def _paper_pair(higher: dict, lower: dict, numeric: dict[str, float], maximize: bool, over: str) -> str:
    """Whether ``higher`` (the paper's higher number) beats ``lower`` here: holds, not resolved or reversed, with the numbers."""
    pair = f"({_point(higher, over)} vs {_point(lower, over)}){_paired(higher, lower, over)}"
    gap = f"{higher['point']} above {lower['point']} (paper: {numeric[higher['point']]:g} vs {numeric[lower['point']]:g})"
    overlap = ("without intervals to compare" if _without_interval(over, higher, lower)
               else "the paired interval holds 0" if over == "seeds" else "the intervals overlap")
    return {
        "holds": f"{gap}: holds, by more than the interval {pair}",
        "not resolved": f"{gap}: not resolved, {overlap} {pair}",
        "reversed": f"{gap}: reversed, {lower['point']} is above by more than the interval {pair}",
    }[_compare(higher, lower, maximize, over)]


def write_csv(rows: list[dict], path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def format_table(rows: list[dict], markdown: bool = False) -> str:
    """The rows as aligned text or, with ``markdown``, a Markdown table; the rollout columns where some
    point has rollouts, the reasons at a confirmation."""
    def cell(column: str, v) -> str:
        return f"{v:.3f}" if isinstance(v, float) and column not in ("paper",) else str(v)

    def seed_cell(row: dict) -> str:  # each seed's own value (and gain over its start), the numbers a pairing reads
        rollouts, gains = per_seed(row, "seed_rollouts"), per_seed(row, "seed_gains")
        values = rollouts or per_seed(row, "seed_values")
        return ", ".join(f"s{seed} {'%d/%d' % tuple(v) if rollouts else format(v, '.3f')}"
                         + (f" ({gains[seed]:+.3f})" if seed in gains else "")
                         for seed, v in sorted(values.items(), key=lambda item: int(item[0])))

    rows = [r | {"per_seed": seed_cell(r)} for r in rows]
    shown = ("point", "n_seeds", "per_seed", "mean", "std", "ci_low", "ci_high", "paper", "pruned", "failed")
    if any(r["episodes"] for r in rows):
        shown += ("successes", "episodes", "rate", "wilson_low", "wilson_high")
    if any(r["chosen"] for r in rows):
        shown += ("chosen",)
    if any(r["start"] != "" for r in rows):
        shown += ("n_start", "start", "gain", "gain_low", "gain_high")
    table = [shown] + [tuple(cell(c, r[c]) for c in shown) for r in rows]
    if markdown:
        lines = ["| " + " | ".join(row) + " |" for row in table]
        return "\n".join([lines[0], "|" + "---|" * len(shown), *lines[1:]])
    widths = [max(len(row[i]) for row in table) for i in range(len(shown))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in table)
