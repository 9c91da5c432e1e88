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


def report(result: dict) -> None:
    """Print the benchmark's result as one JSON object on the last line (floats rounded)."""
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()}))
