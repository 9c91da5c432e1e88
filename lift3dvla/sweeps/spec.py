"""Sweep files: parsing and checking of ``sweeps/*.yaml``, and the grid points they define.

A sweep file names its base configs per ``preset``, the ``stages`` a trial runs, a search ``space`` of
config overrides, ``seeds`` per point, the ``objective``, the ``sampler`` and the ``pruner``. Every
key is checked here, so a typo fails with the file's field and the allowed names before any trial
runs; that the overrides are real config fields is checked by ``lift3dvla.sweeps.validate``.

A two-level file (the GC-MAE ablations) has a ``screening`` and a ``confirmation`` section, each a
study of its own (``--level``): the screening pretrains every grid point and scores it by a feature
probe's R^2 on held-out episodes (minutes a point); the confirmation rolls out a few points, the
screening's best, the paper's best and the grid's ends (hours a point). A section's keys replace the
file's top-level ones for its level; the screening always runs the pretrain stage alone.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

STAGES = ("pretrain", "finetune", "evaluate")
FIT_STAGES = ("pretrain", "finetune")
SAMPLERS = ("grid", "tpe")
TOP_KEYS = ("study", "description", "preset", "presets", "stages", "overrides", "space", "seeds",
            "objective", "sampler", "pruner", "paper", "plot", "screening", "confirmation")
PRESET_KEYS = ("pretrain", "finetune", "evaluate", "overrides")
PARAM_KEYS = ("stage", "key", "values", "labels", "low", "high", "log", "type", "choices")
CHOICE_KEYS = ("stages", *STAGES, "presets")
PLOTS = ("curve", "bars", "table")
LEVELS = ("screening", "confirmation")
LEVEL_SUFFIX = {"screening": "screen", "confirmation": "confirm"}  # of the study names: mask_ratio-cpu-screen
LEVEL_KEYS = {"screening": ("objective", "seeds"), "confirmation": ("stages", "objective", "seeds", "evaluate", "points")}
SCREENING_STAGES = ("pretrain",)  # the stage whose FeatureProbe callback logs probe/<feature>/<target>
SELECTORS = ("best", "paper", "ends")  # the confirmation's points, besides grid labels
REASONS = {"best": "screening's best", "paper": "paper's best", "ends": "grid end"}  # why a point is confirmed
EARLIER_BEST = "an earlier screening's best"  # the best moved since this point's trials ran
BY_HAND = "--points"


def merged_reasons(stored: dict[str, list[str]], now: dict[str, list[str]]) -> dict[str, list[str]]:
    """Why each point of a confirmation study was rolled out, over all its runs: this run's reasons
    (``now``) with the stored ones. The screening's best moves while its seeds complete, so a point
    that was the best and no longer is keeps its trials as EARLIER_BEST; BY_HAND is kept only for a
    point no selector chose."""
    best_now = next((label for label, reasons in now.items() if REASONS["best"] in reasons), None)
    merged = {}
    for label in {**stored, **now}:
        old = [EARLIER_BEST if reason == REASONS["best"] and best_now not in (None, label) else reason
               for reason in stored.get(label, [])]
        reasons = list(dict.fromkeys([*now.get(label, []), *old]))
        if REASONS["best"] in reasons and EARLIER_BEST in reasons:  # the best again
            reasons.remove(EARLIER_BEST)
        if BY_HAND in reasons and len(reasons) > 1:
            reasons.remove(BY_HAND)
        merged[label] = reasons
    return merged


class SweepError(ValueError):
    """A sweep file, storage or study that cannot be run; the message names the field and the fix."""


@dataclass(frozen=True)
class Point:
    """One point of the search space: its Optuna params, a label, the stages and their overrides."""

    label: str
    params: dict[str, Any]
    stages: tuple[str, ...]
    overrides: dict[str, list[tuple[str, Any]]]  # stage -> [(dotted config key or eval option, value)]


@dataclass(frozen=True)
class Param:
    name: str
    stage: str | None = None
    key: str | None = None
    values: list | None = None  # a grid over config values, or categorical for TPE
    labels: list | None = None  # names of ``values`` (the Optuna param, report, ``paper`` keys)
    low: float | None = None    # a range, TPE only
    high: float | None = None
    log: bool = False
    type: str = "float"
    choices: dict[str, dict] | None = None  # named variants: {label: {stages?, <stage>: {key: value}, presets?}}

    @property
    def grid(self) -> list:
        """The Optuna values of this parameter on a grid (labels where given)."""
        if self.choices is not None:
            return list(self.choices)
        return list(self.labels if self.labels is not None else self.values or [])


@dataclass(frozen=True)
class Sweep:
    """A sweep file resolved for one preset."""

    path: str
    study: str
    preset: str
    configs: dict[str, list[str]]           # fit stage -> config files (-c, in order)
    evaluate: dict[str, Any]                # lift3dvla eval options
    stages: tuple[str, ...]
    overrides: dict[str, dict[str, Any]]    # fixed overrides per stage (preset's after the file's)
    space: tuple[Param, ...]
    seeds: tuple[int, ...]
    metric: str
    direction: str
    sampler: dict[str, Any]
    pruner: dict[str, Any] | None
    paper: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    plot: str = "bars"
    # The grid cells this run takes (None: all). Not part of the definition: a later run without them
    # fills in the rest of the same study.
    only_points: tuple[str, ...] | None = None
    only_seeds: tuple[int, ...] | None = None
    # Config files read after every override, per fit stage: the smoke run's toy-size files
    # (``lift3dvla.sweeps.smoke``). Not part of the definition either.
    last_configs: dict[str, list[str]] = field(default_factory=dict)
    # Two-level files: "screening" or "confirmation" ("" for a one-level file); the confirmation's point
    # selectors (``SELECTORS`` and grid labels) and the screening study its "best" comes from; the
    # points this run confirms, each with why (``lift3dvla.sweeps.levels.confirm``; not part of the definition).
    level: str = ""
    selectors: tuple[str, ...] = ()
    screening_study: str = ""
    chosen: dict[str, list[str]] = field(default_factory=dict)

    def definition(self) -> dict:
        """What makes two runs the same study (stored with it; report metadata left out)."""
        return json.loads(json.dumps({
            "preset": self.preset, "configs": self.configs, "evaluate": self.evaluate, "stages": list(self.stages),
            "overrides": self.overrides, "space": [p.__dict__ for p in self.space], "seeds": list(self.seeds),
            "metric": self.metric, "direction": self.direction, "sampler": self.sampler, "pruner": self.pruner,
            **({"level": self.level} if self.level else {}),  # one-level studies keep their stored definition
        }, default=str))

    def point(self, params: dict[str, Any]) -> Point:
        """The point of the given Optuna params (seed excluded)."""
        overrides = {s: list(self.overrides.get(s, {}).items()) for s in STAGES}
        for p in self.space:
            value = params[p.name]
            if p.choices is not None:
                for stage in STAGES:
                    overrides[stage] += list((p.choices[value].get(stage) or {}).items())
            else:
                if p.labels is not None:
                    value = p.values[p.labels.index(value)]
                overrides[p.stage].append((p.key, value))
        stages = point_stages(self.space, params, self.stages, self.level)
        return Point(point_label(params), dict(params), stages, {s: overrides[s] for s in stages})

    def grid_points(self) -> list[Point]:
        """Every point of the grid this level runs (at the screening: those with a pretrain stage)."""
        return [point for point in map(self.point, grid_params(self.space)) if point.stages]

    def confirmation_points(self, best: str | None) -> dict[str, list[str]]:
        """The points the confirmation rolls out, in grid order, each with the selectors that chose it:
        the screening's ``best`` (None: not known yet, left out), the paper's best, the grid's two ends
        (first and last in file order) and any grid label named outright."""
        labels = [point_label(params) for params in grid_params(self.space)]
        picks = {"best": [best] if best is not None else [], "paper": [paper_best(self.paper)],
                 "ends": [labels[0], labels[-1]]}
        reasons: dict[str, list[str]] = {}
        for selector in self.selectors:
            for label in picks.get(selector, [selector]):
                reasons.setdefault(label, []).append(REASONS.get(selector, "named in the file"))
        return {label: reasons[label] for label in labels if label in reasons}

    def cells(self) -> list[tuple[Point, int]]:
        """The (point, seed) grid cells this run takes, in file order."""
        return [(point, seed) for point in self.grid_points() if self.only_points is None or point.label in self.only_points
                for seed in self.seeds if self.only_seeds is None or seed in self.only_seeds]


def grid_params(space: tuple[Param, ...] | list[Param]) -> list[dict[str, Any]]:
    """Every combination of the parameters' grid values, in file order."""
    names = [p.name for p in space]
    return [dict(zip(names, combo)) for combo in itertools.product(*(p.grid for p in space))]


def point_label(params: dict[str, Any]) -> str:
    """``0.6`` for one parameter, ``layers=2,stride=4`` for several (the keys of ``paper``)."""
    def text(value: Any) -> str:
        return value if isinstance(value, str) else json.dumps(value)

    if len(params) == 1:
        return text(next(iter(params.values())))
    return ",".join(f"{k}={text(v)}" for k, v in params.items())


def paper_numbers(paper: dict[str, Any]) -> dict[str, float]:
    """The entries of a ``paper`` mapping that are numbers (success rates in %)."""
    return {k: float(v) for k, v in paper.items()
            if not isinstance(v, bool) and (isinstance(v, (int, float)) or str(v).replace(".", "", 1).isdigit())}


def paper_best(paper: dict[str, Any]) -> str | None:
    """The paper's best point: the one its entry names in words ("best"), else the highest number."""
    numbers = paper_numbers(paper)
    named = [k for k, v in paper.items() if k not in numbers and v != ""]
    return named[0] if named else (max(numbers, key=numbers.get) if numbers else None)


def check_probe_metric(metric: Any) -> None:
    """A screening's objective: ``probe/<feature>/<target>``, which the pretrain stage's FeatureProbe logs."""
    from lift3dvla.evaluation.probe import FEATURES, PROBE_TARGETS

    names = [f"probe/{feature}/{target}" for feature in FEATURES for target in PROBE_TARGETS]
    if metric not in names:
        raise SweepError(f"screening.objective.metric must be a feature probe's R^2 (the screening runs no rollouts), "
                         f"one of {', '.join(names)}; got {metric!r}")


def _mapping(where: str, mapping: Any) -> dict:
    if not isinstance(mapping, dict):
        raise SweepError(f"{where} must be a mapping, got {type(mapping).__name__}: {mapping!r}")
    return mapping


def _check_keys(where: str, mapping: Any, allowed: tuple[str, ...]) -> dict:
    _mapping(where, mapping)
    unknown = [k for k in mapping if k not in allowed]
    if unknown:
        raise SweepError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; allowed: {', '.join(allowed)}")
    return mapping


def _stages(where: str, stages: Any) -> tuple[str, ...]:
    if not isinstance(stages, list) or not stages or any(s not in STAGES for s in stages):
        raise SweepError(f"{where} must be a non-empty list of {', '.join(STAGES)}; got {stages!r}")
    order = [s for s in STAGES if s in stages]
    if list(stages) != order or len(set(stages)) != len(stages):
        raise SweepError(f"{where} must list stages once each, in the order {' -> '.join(STAGES)}; got {stages!r}")
    if "evaluate" in stages and "finetune" not in stages:
        raise SweepError(f"{where}: 'evaluate' rolls out the fine-tuned policy, so it needs 'finetune'; got {stages!r}")
    return tuple(stages)


def _stage_overrides(where: str, mapping: Any) -> dict[str, dict[str, Any]]:
    mapping = _check_keys(where, mapping or {}, STAGES)
    return {stage: dict(_mapping(f"{where}.{stage}", value or {})) for stage, value in mapping.items()}


def _param(name: str, raw: Any, preset: str, sampler: str) -> Param:
    where = f"space.{name}"
    raw = dict(_check_keys(where, raw, PARAM_KEYS))
    if "choices" in raw:
        extra = [k for k in raw if k != "choices"]
        if extra:
            raise SweepError(f"{where}: 'choices' stands alone (each choice holds its overrides); remove {', '.join(extra)}")
        choices = _mapping(f"{where}.choices", raw["choices"])
        if not choices:
            raise SweepError(f"{where}.choices is empty: give at least one named variant")
        resolved = {}
        for label, choice in choices.items():
            choice = dict(_check_keys(f"{where}.choices.{label}", choice or {}, CHOICE_KEYS))
            if "stages" in choice:
                choice["stages"] = list(_stages(f"{where}.choices.{label}.stages", choice["stages"]))
            for stage in STAGES:
                choice[stage] = dict(_mapping(f"{where}.choices.{label}.{stage}", choice.get(stage) or {}))
            # A choice's extra overrides under the chosen preset (e.g. the paper's CLIP weights), after its own.
            extra = _mapping(f"{where}.choices.{label}.presets", choice.pop("presets", None) or {}).get(preset) or {}
            for stage, overrides in _stage_overrides(f"{where}.choices.{label}.presets.{preset}", extra).items():
                choice[stage].update(overrides)
            resolved[str(label)] = choice
        return Param(name, choices=resolved)
    if raw.get("stage") not in STAGES or not isinstance(raw.get("key"), str):
        raise SweepError(f"{where} needs 'stage' (one of {', '.join(STAGES)}) and 'key' (a dotted config field), "
                         f"or 'choices'; got stage={raw.get('stage')!r}, key={raw.get('key')!r}")
    values = raw.get("values")
    if isinstance(values, dict):  # values per preset
        if preset not in values:
            raise SweepError(f"{where}.values has no entry for preset {preset!r}; it has {', '.join(values)}")
        values = values[preset]
    if values is None:
        if sampler == "grid" or "low" not in raw or "high" not in raw:
            raise SweepError(f"{where} needs 'values' (a list){'' if sampler == 'grid' else ' or low and high'}")
        if raw.get("type", "float") not in ("float", "int"):
            raise SweepError(f"{where}.type must be float or int, got {raw['type']!r}")
        if not raw["low"] < raw["high"]:
            raise SweepError(f"{where}: low={raw['low']} must be below high={raw['high']}")
        return Param(name, raw["stage"], raw["key"], low=float(raw["low"]), high=float(raw["high"]),
                     log=bool(raw.get("log", False)), type=raw.get("type", "float"))
    if not isinstance(values, list) or not values:
        raise SweepError(f"{where}.values is empty: an empty grid runs nothing; give at least one value")
    labels = raw.get("labels")
    if labels is not None and (not isinstance(labels, list) or len(labels) != len(values) or len(set(map(str, labels))) != len(labels)):
        raise SweepError(f"{where}.labels must be a list of {len(values)} distinct names, one per value; got {labels!r}")
    return Param(name, raw["stage"], raw["key"], values=list(values), labels=labels)


def parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["pretrain.trainer.max_steps=60", ...]`` (``--set``) as overrides per stage; values are YAML."""
    overrides: dict[str, dict[str, Any]] = {}
    for item in items:
        stage, _, rest = item.partition(".")
        key, equals, value = rest.partition("=")
        if stage not in STAGES or not key or not equals:
            raise SweepError(f"--set {item!r}: give STAGE.KEY=VALUE with STAGE one of {', '.join(STAGES)}, "
                             f"e.g. pretrain.trainer.max_steps=60 or evaluate.episodes=10")
        overrides.setdefault(stage, {})[key] = yaml.safe_load(value)
    return overrides


def _read(path: Path) -> dict:
    if not path.is_file():
        raise SweepError(f"sweep file {path} not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise SweepError(f"{path} is not valid YAML: {error}") from None
    raw = _check_keys(str(path), raw, TOP_KEYS)
    given = [level for level in LEVELS if level in raw]
    if given and len(given) != len(LEVELS):
        raise SweepError(f"{path}: a two-level sweep has both {' and '.join(LEVELS)} sections; it has only {given[0]}")
    return raw


def sweep_levels(path: str | Path) -> tuple[str, ...]:
    """The file's levels: ``LEVELS`` for a two-level file, () for a one-level one."""
    return tuple(level for level in LEVELS if level in _read(Path(path)))


def load_sweep(path: str | Path, preset: str | None = None, study: str | None = None,
               extra_overrides: dict[str, dict[str, Any]] | None = None, only_points: list[str] | None = None,
               only_seeds: list[int] | None = None, level: str | None = None) -> Sweep:
    """Read and check a sweep file; ``preset`` / ``study`` override the file's. ``extra_overrides``
    (``--set``) go after the preset's and are part of the study's definition; ``only_points`` /
    ``only_seeds`` pick the grid cells this run takes. ``level`` picks a two-level file's study (a
    study name, the file's or ``study``, gets the level's suffix: ``mask_ratio-cpu-screen``)."""
    path = Path(path)
    raw = _read(path)
    levels = tuple(name for name in LEVELS if name in raw)
    if level is not None and level not in LEVELS:
        raise SweepError(f"--level {level!r}: allowed: {', '.join(LEVELS)}")
    if levels and level is None:
        raise SweepError(f"{path} has two levels: give --level screening (the probe screen, first) or --level confirmation (rollouts)")
    if level is not None and not levels:
        raise SweepError(f"--level {level}: {path} has no {' or '.join(LEVELS)} section (a one-level sweep); leave --level out")
    section = dict(_check_keys(level, raw[level] or {}, LEVEL_KEYS[level])) if level else {}
    raw = {**raw, **{key: value for key, value in section.items() if key not in ("evaluate", "points")}}
    where = lambda key: f"{level}.{key}" if key in section else key  # noqa: E731  (the field a message names)
    presets = _mapping("presets", raw.get("presets") or {})
    preset = preset or raw.get("preset")
    if preset not in presets:
        raise SweepError(f"preset {preset!r} is not in the file's presets: {', '.join(presets) or '(none)'}")
    chosen = _check_keys(f"presets.{preset}", presets[preset] or {}, PRESET_KEYS)
    stages = SCREENING_STAGES if level == "screening" else _stages(where("stages"), raw.get("stages"))
    if level == "confirmation" and "evaluate" not in stages:
        raise SweepError(f"{where('stages')}: the confirmation rolls its points out, so its stages end with evaluate; got {list(stages)!r}")
    sampler = raw.get("sampler", "grid")
    sampler = dict(sampler) if isinstance(sampler, dict) else {"name": sampler}
    if sampler.get("name") not in SAMPLERS:
        raise SweepError(f"sampler must be one of {', '.join(SAMPLERS)} (or {{name: tpe, n_trials: N, seed: S}}); got {raw.get('sampler')!r}")
    _check_keys("sampler", sampler, ("name",) if sampler["name"] == "grid" else ("name", "n_trials", "seed", "n_startup_trials"))
    space = raw.get("space")
    if not isinstance(space, dict) or not space:
        raise SweepError("space is empty: give at least one parameter (an empty grid runs nothing)")
    params = tuple(_param(str(name), value, preset, sampler["name"]) for name, value in space.items())
    if "seed" in space:
        raise SweepError("space: 'seed' is reserved (it is the seeds-per-point axis); rename the parameter")
    seeds = raw.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise SweepError(f"{where('seeds')} must be a non-empty list of distinct integers >= 0; got {seeds!r}")
    if sampler["name"] == "tpe" and len(seeds) != 1:
        raise SweepError(f"sampler tpe runs each sampled point once: give one seed, got {seeds!r}")
    objective = _check_keys(where("objective"), raw.get("objective") or {}, ("metric", "direction"))
    direction = objective.get("direction", "maximize")
    if direction not in ("maximize", "minimize") or not isinstance(objective.get("metric"), str):
        raise SweepError(f"{where('objective')} needs metric (a logged scalar) and direction maximize|minimize; got {objective!r}")
    if level == "screening":
        check_probe_metric(objective["metric"])
    configs = {}
    for stage in FIT_STAGES:
        files = chosen.get(stage)
        files = [files] if isinstance(files, str) else files
        if stage in _possible_stages(params, stages, level) and not files:
            raise SweepError(f"presets.{preset}.{stage} must name the base config file(s) of the {stage} stage")
        configs[stage] = list(files or [])
    overrides = _stage_overrides("overrides", raw.get("overrides"))
    for stage, extra in _stage_overrides(f"presets.{preset}.overrides", chosen.get("overrides")).items():
        overrides[stage] = {**overrides.get(stage, {}), **extra}
    for stage, extra in (extra_overrides or {}).items():
        overrides[stage] = {**overrides.get(stage, {}), **extra}
    pruner = raw.get("pruner")
    if pruner is not None and (not isinstance(pruner, dict) or not isinstance(pruner.get("class"), str)):
        raise SweepError(f"pruner must be null or {{class: MedianPruner, <its arguments>}} (a class of optuna.pruners); got {pruner!r}")
    plot = raw.get("plot", "bars")
    if plot not in PLOTS:
        raise SweepError(f"plot must be one of {', '.join(PLOTS)}; got {plot!r}")
    if (only_points is not None or only_seeds is not None) and sampler["name"] != "grid":
        raise SweepError("--points and --seeds pick cells of a grid; this sweep's sampler is tpe")
    if only_seeds is not None and (not only_seeds or any(s not in seeds for s in only_seeds)):
        raise SweepError(f"--seeds: {only_seeds} must be some of the file's seeds {seeds}")
    base = study or raw.get("study") or f"{path.stem}-{preset}"
    evaluate = {**_mapping(f"presets.{preset}.evaluate", chosen.get("evaluate") or {}),
                **_mapping(f"{level}.evaluate", section.get("evaluate") or {})}  # the confirmation's rollouts per trial
    if level == "screening":  # no rollouts
        evaluate = {}
    sweep = Sweep(
        path=str(path), study=f"{base}-{LEVEL_SUFFIX[level]}" if level else base, preset=preset, configs=configs,
        evaluate=evaluate, stages=stages, overrides=overrides, space=params, seeds=tuple(seeds), metric=objective["metric"],
        direction=direction, sampler=sampler, pruner=pruner, paper={str(k): v for k, v in (raw.get("paper") or {}).items()},
        description=str(raw.get("description", "")), plot=plot,
        only_points=tuple(only_points) if only_points is not None else None,
        only_seeds=tuple(only_seeds) if only_seeds is not None else None,
        level=level or "", screening_study=f"{base}-{LEVEL_SUFFIX['screening']}" if level == "confirmation" else "",
    )
    if level == "confirmation":
        sweep = replace(sweep, selectors=_selectors(section.get("points", list(SELECTORS)), sweep))
    if only_points is not None:
        labels = [p.label for p in sweep.grid_points()]
        unknown = [p for p in only_points if p not in labels]
        if unknown or not only_points:
            raise SweepError(f"--points: unknown point(s) {', '.join(unknown) or '(none given)'}; the "
                             f"{f'{level} level' if level else 'grid'}'s points: {', '.join(labels)}")
    return sweep


def _selectors(points: Any, sweep: Sweep) -> tuple[str, ...]:
    """``confirmation.points``: among ``SELECTORS`` and the grid's labels."""
    labels = [p.label for p in sweep.grid_points()]
    if not isinstance(points, list) or not points:
        raise SweepError(f"confirmation.points must be a non-empty list of {', '.join(SELECTORS)} or grid points; got {points!r}")
    unknown = [str(p) for p in points if str(p) not in (*SELECTORS, *labels)]
    if unknown:
        raise SweepError(f"confirmation.points: unknown {', '.join(unknown)}; allowed: {', '.join(SELECTORS)} or a grid point "
                         f"({', '.join(labels)})")
    if "paper" in map(str, points) and paper_best(sweep.paper) is None:
        raise SweepError("confirmation.points: 'paper' needs the paper's best point in the file's `paper` mapping, which has none")
    return tuple(dict.fromkeys(map(str, points)))


def point_stages(space: tuple[Param, ...], params: dict[str, Any], stages: tuple[str, ...], level: str | None) -> tuple[str, ...]:
    """The stages the point ``params`` runs: the last of its choices that names its own ``stages`` (the
    RGB baseline: no pretraining), else ``stages``; at a screening the pretraining alone, so a choice
    without it is not run there (it has nothing to probe). The report reads a stored study's points the same way."""
    for p in space:
        if p.choices is not None:
            stages = tuple(p.choices[params[p.name]].get("stages", stages))
    return tuple(s for s in stages if s in SCREENING_STAGES) if level == "screening" else tuple(stages)


def _possible_stages(params: tuple[Param, ...], stages: tuple[str, ...], level: str | None = None) -> set[str]:
    """Every stage some point may run (a choice may name its own stages; the screening only pretrains)."""
    possible = set(stages)
    for p in params:
        for choice in (p.choices or {}).values():
            possible.update(choice.get("stages", ()))
    return possible & set(SCREENING_STAGES) if level == "screening" else possible
