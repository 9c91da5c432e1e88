"""Helpers shared by the benchmark scripts: warmed-up median timings and the closing JSON line."""

from __future__ import annotations

import json
import statistics
import time
from typing import Callable


def median_ms(fn: Callable[[], object], repeats: int = 10, warmup: int = 2) -> float:
    """Median wall time of ``fn`` in milliseconds after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def interleaved_median_ms(
    fns: dict[str, Callable[[], object]], repeats: int = 10, warmup: int = 2, alternate: bool = False
) -> dict[str, float]:
    """``median_ms`` of each of ``fns``, timed round-robin (one call of each per round), so that a load
    change on a shared machine hits every one alike and their ratios hold; ``alternate``: every other
    round in reverse order, so that none always runs first (after another's caches and allocations)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(repeats):
        for name, fn in (reversed(fns.items()) if alternate and round_ % 2 else fns.items()):
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1000)
    return {name: statistics.median(t) for name, t in times.items()}


def report(result: dict) -> None:
    """Print the benchmark's result as one JSON object on the last line (floats rounded)."""
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()}))


def preset_model_args(config: str, cls: type, **overrides) -> dict:
    """The ``model.init_args`` of a preset in ``configs/`` (so a benchmark measures what the preset trains)
    for ``cls``, with ``overrides``: groups of settings (the VLA's ``llm``, ``action_layers``, ...) become
    the dataclasses ``cls`` takes, as LightningCLI builds them; paths to files the benchmark does not have
    are dropped."""
    import dataclasses
    import os
    import typing

    import yaml

    path = os.path.join(os.path.dirname(__file__), "..", "configs", config)
    with open(path) as f:
        args = dict(yaml.safe_load(f)["model"]["init_args"])
    args.pop("encoder_path", None)
    hints = typing.get_type_hints(cls.__init__)
    groups = {k: hints[k](**v) for k, v in args.items() if isinstance(v, dict) and dataclasses.is_dataclass(hints.get(k))}
    return {**args, **groups, **overrides}
