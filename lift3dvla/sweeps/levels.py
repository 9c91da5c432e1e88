"""The second level of a two-level sweep: which points the confirmation rolls out.

The confirmation's ``points`` selectors (``lift3dvla.sweeps.spec.SELECTORS``) are resolved here
against the screening study's storage: ``best`` is the screening point with the best mean over its
seeds (complete trials only; ties go to the first in grid order), beside the paper's best point and
the grid's ends, which the file alone gives. So the confirmation runs after its screening; before
the screening has a complete trial it is refused in one line naming the screening study. Points
picked by hand (``--points``) need no screening, and each keeps the reasons the selectors give it,
so a report says "paper's best" of a point the paper names however its trials were started.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import optuna

from lift3dvla.sweeps.spec import BY_HAND, Sweep, SweepError

log = logging.getLogger(__name__)


def screening_best(study: optuna.Study) -> str | None:
    """The screening study's best point by its mean over seeds (None: no complete trial yet)."""
    from lift3dvla.sweeps.report import best_row, summarize

    best = best_row(summarize(study), study.direction.name.lower())
    return best["point"] if best else None


def _screening_study(sweep: Sweep, storage_url: str) -> tuple[optuna.Study | None, str]:
    """The screening study, or None and why not."""
    from lift3dvla.sweeps.report import load_study

    try:
        return load_study(sweep.screening_study, storage_url), ""
    except SweepError as error:
        return None, str(error)


def confirm(sweep: Sweep, storage_url: str, required: bool = True) -> Sweep:
    """The confirmation with the points it rolls out as its cells (``only_points``) and why each
    (``chosen``). ``required=False`` (a dry run): without screening results, the other points alone.
    Points already picked by hand (``only_points``) stay as they are, each chosen as BY_HAND beside
    any selector's reason for it (the screening's best only where the screening study has one)."""
    by_hand = sweep.only_points is not None
    best = None
    if "best" in sweep.selectors:
        study, why = _screening_study(sweep, storage_url)
        best = screening_best(study) if study is not None else None
        if best is None and not by_hand:
            from lift3dvla.sweeps.storage import redact

            reason = why or f"it has no complete trial in {redact(storage_url)}"
            message = (f"confirmation.points: 'best' needs a complete trial of the screening study {sweep.screening_study!r}, "
                       f"but {reason}; run `lift3dvla sweep {sweep.path} --level screening` first (or pick the points with --points)")
            if required:
                raise SweepError(message)
            log.info("the screening's best point is not known yet (%s): the confirmation's other points only", reason)
    chosen = sweep.confirmation_points(best)
    if by_hand:
        return replace(sweep, chosen={label: [*chosen.get(label, []), BY_HAND] for label in sweep.only_points})
    return replace(sweep, only_points=tuple(chosen), chosen=chosen)
