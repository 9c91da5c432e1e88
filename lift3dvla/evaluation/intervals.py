"""Interval estimates of success rates, kept free of the rollout machinery (no torch, no MuJoCo) so that
``sweep-report`` and the results scripts read them without loading the simulator."""

from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95% at z = 1.96): the rates p whose score test
    |successes / trials - p| <= z sqrt(p (1 - p) / trials) does not reject. Unlike the normal interval
    it stays inside [0, 1] and is not empty at 0 or ``trials`` successes."""
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    rate, z2 = successes / trials, z * z
    centre = (rate + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z / (1 + z2 / trials) * math.sqrt(rate * (1 - rate) / trials + z2 / (4 * trials * trials))
    return max(0.0, centre - half), min(1.0, centre + half)
