"""``lift3dvla sweep`` and ``lift3dvla sweep-report``.

    lift3dvla sweep sweeps/mask_ratio.yaml --level screening|confirmation [--storage URL] [--n-trials N] [--workers N]
        [--preset cpu] [--dry-run [--smoke]] [--set STAGE.KEY=VALUE ...] [--points 0.2,0.6] [--seeds 0] [--study NAME]
    lift3dvla sweep-report STUDY [--storage URL] [--out results.csv]

A two-level sweep file runs its ``--level screening`` study first (every point, scored by a feature
probe), then its ``--level confirmation`` study (rollouts of the points chosen from the screening's
results); ``--dry-run`` without ``--level`` checks and prints both.

The default storage is the SQLite file ``runs/sweeps/optuna.db``; with ``postgresql://...`` workers on
many machines share one study. Each trial logs to ``runs/sweeps/<study>/trial_<n>/``.

Exit codes: 0 every trial of this run completed or was pruned; 1 some trial of this run failed (the
summary at the end names each); 2 the sweep was refused before any trial (one line naming the field).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from lift3dvla.parsing import OneLineArgumentParser
from lift3dvla.sweeps import SweepError, load_sweep
from lift3dvla.sweeps.spec import BY_HAND, LEVELS, REASONS, parse_set, sweep_levels

log = logging.getLogger("lift3dvla.sweeps")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog="lift3dvla sweep", description="Run an Optuna sweep file.")
    parser.add_argument("sweep", help="sweep file, e.g. sweeps/mask_ratio.yaml")
    parser.add_argument("--storage", default=None, help="Optuna storage URL (default: sqlite:///<runs-dir>/optuna.db)")
    parser.add_argument("--runs-dir", default="runs/sweeps", help="trial logs go to <runs-dir>/<study>/trial_<n> (default runs/sweeps)")
    parser.add_argument("--preset", default=None, help="cpu or paper: which base configs (default: the file's preset)")
    parser.add_argument("--study", default=None, help="study name (default: the file's `study`, else <file stem>-<preset>; "
                        "a two-level file's levels add -screen / -confirm)")
    parser.add_argument("--level", default=None, choices=LEVELS, help="a two-level sweep file's study: screening (feature "
                        "probe, every point) or confirmation (rollouts of the screening's best, the paper's best and the grid's ends)")
    parser.add_argument("--n-trials", type=int, default=None, help="start at most N trials in this run (default: until done)")
    parser.add_argument("--workers", type=int, default=1, help="trials run at once by this process (default 1)")
    parser.add_argument("--heartbeat", type=int, default=30, help="seconds between a running trial's heartbeats; "
                        "a trial silent for 3 beats (a killed sweep) is failed and its point rerun (default 30)")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE",
                        help="an extra fixed override, after the preset's (repeatable), e.g. pretrain.trainer.max_steps=60 "
                             "or evaluate.episodes=5: a smaller budget; it changes the study's definition, so give a new --study")
    parser.add_argument("--points", default=None, help="comma-separated grid point labels to run now (default: all; at the "
                        "confirmation: the points its file chooses, from the screening's results)")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds of the file's to run now (default: all)")
    parser.add_argument("--dry-run", action="store_true", help="check everything (the pre-flight builds each stage once) and print the trials, run nothing")
    parser.add_argument("--smoke", action="store_true", help="with --dry-run: also run the first cell's stages for real at toy "
                        "size (configs/smoke/tiny-*.yaml after every override: 2 steps, 1 rollout of 5 steps), pretraining to eval.json")
    return parser


def _setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout, force=True)
    for noisy in ("optuna", "lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def dry_run(sweep, points, runs_dir: str = "runs/sweeps") -> None:
    from lift3dvla.sweeps.stages import eval_args, fit_args

    level = f", level {sweep.level}" if sweep.level else ""
    print(f"sweep {sweep.path}: study {sweep.study!r}{level}, preset {sweep.preset}, sampler {sweep.sampler['name']}, "
          f"objective {sweep.direction} {sweep.metric}")
    if sweep.sampler["name"] == "tpe":
        print(f"{sweep.sampler.get('n_trials', 20)} TPE trials over: " + ", ".join(
            f"{p.name} ({p.stage}.{p.key}: {p.grid or [p.low, p.high]}{' log' if p.log else ''})" for p in sweep.space))
        cells = [(points[0], sweep.seeds[0])]
        print("an example trial:")
    else:
        cells = sweep.cells()
        chosen = {point.label for point, _ in cells}
        print(f"{len(cells)} trials ({len(chosen)} points x {len(cells) // max(len(chosen), 1)} seeds):")
    reasons = {reason for point_reasons in sweep.chosen.values() for reason in point_reasons}
    # The best is not known yet, unless it is chosen already or the points are picked by hand (only those run then).
    if sweep.level == "confirmation" and "best" in sweep.selectors and not reasons & {REASONS["best"], BY_HAND}:
        print(f"  (and the screening's best point, once the study {sweep.screening_study!r} has a complete trial)")
    numbers = {}
    for n, (point, seed) in enumerate(cells):
        numbers.setdefault(point.label, []).append((n, seed))
    for point in points:
        if point.label not in numbers:
            continue
        trials = ", ".join(f"trial {n} seed {seed}" for n, seed in numbers[point.label])
        why = f"; chosen as {', '.join(sweep.chosen[point.label])}" if point.label in sweep.chosen else ""
        print(f"  point {point.label} (paper: {sweep.paper.get(point.label, '-')}{why}): {trials}")
        n, seed = numbers[point.label][0]
        encoder = "<pretrain>/checkpoints/encoder.pt" if "pretrain" in point.stages else None
        for stage in point.stages:
            if stage == "evaluate":
                args = eval_args(sweep, point, "<finetune>/checkpoints/last.ckpt", f"<trial_{n}>/eval.json")
            else:
                args = fit_args(sweep, point, stage, seed=seed, save_dir=f"{runs_dir}/{sweep.study}", trial=n,
                                trial_id=n, encoder=encoder)
            print(f"    {stage}: lift3dvla {' '.join(args)}")


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.workers < 1 or (args.n_trials is not None and args.n_trials < 1) or args.heartbeat < 1:
        parser.error("--workers, --n-trials and --heartbeat must be >= 1")
    if args.smoke and not args.dry_run:
        parser.error("--smoke goes with --dry-run (it checks the stages at toy size instead of running the sweep)")
    _setup_logging()
    from lift3dvla.sweeps.storage import default_storage

    runs_dir = Path(args.runs_dir)
    url = args.storage or default_storage(runs_dir)
    try:
        # A dry run of a two-level file without --level checks and prints both levels.
        levels = [args.level] if args.level or not args.dry_run else list(sweep_levels(args.sweep)) or [None]
        sweeps = [_load(args, level) for level in levels]  # every level's file checks before any level's long ones
        checked = [_check(args, sweep, url) for sweep in sweeps]
        if args.dry_run:
            for sweep, points in checked:
                dry_run(sweep, points, args.runs_dir)
                if args.smoke:
                    from lift3dvla.sweeps.smoke import smoke

                    for stage, command in smoke(sweep, points).items():
                        print(f"  smoke {stage}: ok (lift3dvla {' '.join(command)})")
            return 0
        sweep, _ = checked[0]
        from lift3dvla.sweeps.runner import Run, run_sweep
        from lift3dvla.sweeps.storage import open_storage, open_study, redact

        storage = open_storage(url, heartbeat=args.heartbeat)
        study = open_study(sweep, storage)
    except SweepError as error:
        print(f"lift3dvla sweep: {error}", file=sys.stderr)
        return 2
    run = Run(sweep, study, storage, storage.url, runs_dir / sweep.study, max_trials=args.n_trials)
    log.info("study %r in %s: %s", sweep.study, redact(url), f"{len(sweep.cells())} grid trials"
             if sweep.sampler["name"] == "grid" else f"{sweep.sampler.get('n_trials', 20)} TPE trials")
    counts = run_sweep(run, args.workers)
    states = [t.state.name for t in study.get_trials(deepcopy=False)]
    log.info("report: lift3dvla sweep-report %s --storage %s --out results.csv", sweep.study, redact(url))
    log.info("study: %s", _counts({s: states.count(s) for s in sorted(set(states))}))
    log.info("this run: %s", ", ".join(f"{counts.get(s, 0)} {word}" for s, word in RUN_STATES) if counts else "nothing to do")
    for number, error in sorted(run.failed):
        log.info("  trial %d failed: %s", number, error)
    return 1 if run.failed else 0  # 1: some trial of this run failed (its error: above, and the trial's `error`)


RUN_STATES = (("COMPLETE", "completed"), ("PRUNED", "pruned"), ("FAIL", "failed"))


def _load(args: argparse.Namespace, level: str | None):
    """The sweep file at one level, with the command line's choices (the smoke's toy-size stages too)."""
    seeds = None
    if args.seeds is not None:
        try:
            seeds = [int(s) for s in args.seeds.split(",")]
        except ValueError:
            raise SweepError(f"--seeds must be comma-separated integers, got {args.seeds!r}") from None
    sweep = load_sweep(args.sweep, args.preset, args.study, extra_overrides=parse_set(args.set),
                       only_points=args.points.split(",") if args.points is not None else None, only_seeds=seeds, level=level)
    if args.smoke:  # the checks below, the printed commands and the smoke run all see the toy-size stages
        from lift3dvla.sweeps.smoke import smoke_sweep

        sweep = smoke_sweep(sweep)
    return sweep


def _check(args: argparse.Namespace, sweep, url: str):
    """The sweep and its points after every check that comes before a trial: the storage URL, the
    confirmation's points from the screening's results, the overrides, the pre-flight."""
    from lift3dvla.sweeps.preflight import preflight
    from lift3dvla.sweeps.storage import build_pruner, normalize_url
    from lift3dvla.sweeps.validate import validate

    normalize_url(url)  # a URL we cannot open, before the pre-flight's work
    if sweep.level == "confirmation":
        from lift3dvla.sweeps.levels import confirm

        sweep = confirm(sweep, url, required=not args.dry_run)
    build_pruner(sweep.pruner)
    points = sweep.grid_points() if sweep.sampler["name"] == "grid" else [_example_point(sweep)]
    validate(sweep, points)
    preflight(sweep, points)  # builds one cell per stage list: a refused setting fails here, not in every trial
    return sweep, points


def _counts(counts: dict) -> str:
    return ", ".join(f"{n} {state.lower()}" for state, n in counts.items())


def _example_point(sweep):
    """A point of a TPE space (the middle of each range) to validate the overrides with."""
    params = {}
    for p in sweep.space:
        if p.grid:
            params[p.name] = p.grid[0]
        else:
            mid = (p.low * p.high) ** 0.5 if p.log else (p.low + p.high) / 2
            params[p.name] = int(round(mid)) if p.type == "int" else mid
    return sweep.point(params)


def _level(study) -> str:
    """", screening level" / ", confirmation level of the screening study X" ("" for a one-level study)."""
    level = study.user_attrs.get("level") or study.user_attrs.get("definition", {}).get("level", "")
    screening = study.user_attrs.get("screening_study")
    return f", {level} level" + (f" of the screening study {screening}" if screening else "") if level else ""


def report_main(argv: list[str]) -> int:
    from lift3dvla.sweeps.report import load_study, summarize, write_csv
    from lift3dvla.sweeps.storage import default_storage

    parser = OneLineArgumentParser(prog="lift3dvla sweep-report",
                                     description="Mean and std across seeds per point, beside the paper's numbers.")
    parser.add_argument("study", help="study name (printed by lift3dvla sweep, e.g. mask_ratio-cpu)")
    parser.add_argument("--storage", default=default_storage(), help="Optuna storage URL (default sqlite:///runs/sweeps/optuna.db)")
    parser.add_argument("--out", default=None, help="write the rows as CSV here")
    parser.add_argument("--markdown", default=None, help="write the report (table and statements) as Markdown here")
    args = parser.parse_args(argv)
    try:
        study = load_study(args.study, args.storage)
    except SweepError as error:
        print(f"lift3dvla sweep-report: {error}", file=sys.stderr)
        return 2
    rows = summarize(study)
    screening_metric = None  # what a confirmation's encoders were screened by, where that study is in the storage
    if study.user_attrs.get("screening_study"):
        try:
            screening_metric = load_study(study.user_attrs["screening_study"], args.storage).user_attrs.get("definition", {}).get("metric")
        except SweepError:
            pass
    print(_report(args.study, study, rows, screening_metric=screening_metric))
    if args.out:
        write_csv(rows, args.out)
        print(f"wrote {args.out}")
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(_report(args.study, study, rows, markdown=True, screening_metric=screening_metric) + "\n")
        print(f"wrote {args.markdown}")
    return 0


def _report(name: str, study, rows: list[dict], markdown: bool = False, screening_metric: str | None = None) -> str:
    """The printed report: what the columns are, the table, the ordering statements (over seeds, and over
    pooled rollouts where there are some), and at a confirmation whose screening study is known
    (``screening_metric``) whether that objective ranks its trials as their rollouts do; ``markdown``:
    the same as Markdown, for docs and notebooks."""
    from lift3dvla.sweeps.report import (format_table, machines_statement, ordering_statements, points_not_run,
                                         screening_against_rollouts, screening_statement)

    rollouts = any(r["episodes"] for r in rows)
    not_run = points_not_run(study)
    header = (f"study {name}{_level(study)} ({rows[0]['metric'] if rows else 'no trials yet'}; paper: METHOD.md, % success; "
              "ci: 95% t interval over seeds" + ("; wilson: 95% interval of every seed's rollouts pooled" if rollouts else "")
              + (f"; not run at this level: {', '.join(not_run)}" if not_run else "") + ")")
    direction = study.direction.name.lower()
    parts = [header, format_table(rows, markdown), "\n".join(f"- {line}" for line in ordering_statements(rows, direction))]
    if rollouts:
        parts += ["pooled rollouts (Wilson intervals):",
                  "\n".join(f"- {line}" for line in ordering_statements(rows, direction, over="rollouts"))]
    if rollouts and screening_metric:
        parts.append(screening_statement(screening_against_rollouts(study.get_trials(deepcopy=False), screening_metric),
                                         screening_metric))
    machines = machines_statement(study)
    if machines:
        parts.append(machines)
    return "\n\n".join(parts) if markdown else "\n".join(parts)
