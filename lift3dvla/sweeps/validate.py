"""Check, before any trial runs, that every override of a sweep is a real config field with a valid
value: each point's fit stages are parsed in-process by LightningCLI's own parser (no class is
instantiated, nothing is trained), eval options against ``lift3dvla eval``'s parser."""

from __future__ import annotations

import logging

from lift3dvla.parsing import build_eval_parser
from lift3dvla.parsing.lightning import parse_fit
from lift3dvla.sweeps.spec import Point, Sweep, SweepError
from lift3dvla.sweeps.stages import RUNNER_EVAL, eval_options, fit_args, option_name, resolve_config

EXAMPLE_TRIAL = {"save_dir": "runs/sweeps/check", "trial": 0, "trial_id": 0}


def _where(sweep: Sweep, point: Point, stage: str) -> str:
    names = [p.name for p in sweep.space]
    return f"{sweep.path}: point {point.label!r} ({', '.join(f'space.{n}' for n in names)}, overrides.{stage}, presets.{sweep.preset}.{stage})"


def validate(sweep: Sweep, points: list[Point]) -> None:
    """Raise SweepError naming the sweep-file field of the first override that does not parse."""
    logging.getLogger("lightning.fabric.utilities.seed").setLevel(logging.WARNING)
    for stage in sweep.configs:
        for i, config in enumerate(sweep.configs[stage]):
            if resolve_config(config) is None:
                raise SweepError(f"presets.{sweep.preset}.{stage}[{i}]: config file {config} not found (relative paths: "
                                 f"from the current directory or the project root)")
    options = {opt for action in build_eval_parser()._actions for opt in action.option_strings}
    checked: set[tuple] = set()
    for point in points:
        for stage in point.stages:
            if stage == "evaluate":
                for name in eval_options(sweep, point):
                    if option_name(name) not in options:
                        raise SweepError(f"{_where(sweep, point, stage)}: {name!r} is not an option of lift3dvla eval; allowed: "
                                         f"{', '.join(sorted(o[2:] for o in options if o.startswith('--') and o[2:] not in RUNNER_EVAL))}")
                continue
            args = fit_args(sweep, point, stage, seed=sweep.seeds[0], encoder="encoder.pt", **EXAMPLE_TRIAL)
            key = tuple(args)
            if key in checked:
                continue
            checked.add(key)
            error = parse_fit(args[1:])  # run=False: no subcommand
            if error is not None:
                raise SweepError(f"{_where(sweep, point, stage)}: the {stage} config does not accept these overrides:\n"
                                 f"{_short(error)}\n(check the names with: lift3dvla {' '.join(args[:3])} --print_config)")


def _short(error: str, lines: int = 12) -> str:
    """jsonargparse's nested Union message, cut to its informative lines."""
    kept = [line for line in error.splitlines() if "NestedArg" not in line and "Given value type" not in line]
    return "\n".join(kept[:lines])

