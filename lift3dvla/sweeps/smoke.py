"""``lift3dvla sweep FILE --dry-run --smoke``: the first cell's stages run for real, at toy size.

The pre-flight builds each fit stage up to its first step; the smoke run goes further, the trial's
own way (``run_trial_stages``: each stage a ``lift3dvla`` subprocess, the pretrain stage's
``encoder.pt`` into the finetune stage, its ``last.ckpt`` into ``lift3dvla eval``), with each fit
stage's configs followed, after every override, by the smoke file of its model
(``configs/smoke/tiny-*.yaml``: a 1-block tiny ViT, a 2-layer LLaMA, 2 steps, 1 rollout of 5 steps)
and the evaluate stage cut to one rollout of 5 steps in this process. So the preset's own settings
(precision, LoRA, trainable sets, callbacks) are exercised from pretraining to ``eval.json``, in about
a minute on a CPU. The logs go to a temporary directory, kept (and named) only when a stage fails.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from lift3dvla.sweeps.preflight import preflight_cells
from lift3dvla.sweeps.spec import Point, Sweep, SweepError
from lift3dvla.sweeps.stages import StageFailed, config_value, merged_config, run_trial_stages

log = logging.getLogger(__name__)

# The model class a stage's configs name -> the smoke file that shrinks it (LightningCLI refuses keys
# a model does not accept, so each kind of model has its own).
SMOKE_CONFIGS = {
    "lift3dvla.training.GCMAE": "configs/smoke/tiny-gcmae.yaml",
    "lift3dvla.training.SingleTaskPolicy": "configs/smoke/tiny-mlp.yaml",
    "lift3dvla.training.LayerwiseVLA": "configs/smoke/tiny-vla.yaml",
}
SMOKE_EVAL = {"episodes": 1, "max_steps": 5, "workers": 0}


def model_class(configs: list[str]) -> str | None:
    """The ``model.class_path`` the last of ``configs`` that names one gives."""
    found = config_value(merged_config(configs), "model.class_path")
    return found if isinstance(found, str) and found else None


def smoke_config(stage: str, configs: list[str]) -> str:
    """The smoke file of a fit stage's model; SweepError naming the stage when there is none."""
    name = model_class(configs)
    if name not in SMOKE_CONFIGS:
        raise SweepError(f"{stage}.model.class_path: --smoke has no smoke file for {name!r}; "
                         f"it knows {', '.join(SMOKE_CONFIGS)}")
    return SMOKE_CONFIGS[name]


def smoke_sweep(sweep: Sweep) -> Sweep:
    """The sweep with each fit stage's smoke file read last, no pruning, and its own evaluate options."""
    last = {stage: [smoke_config(stage, configs)] for stage, configs in sweep.configs.items() if configs}
    return replace(sweep, last_configs=last, pruner=None, evaluate={**sweep.evaluate, **SMOKE_EVAL})


def smoke(sweep: Sweep, points: list[Point]) -> dict[str, list[str]]:
    """Run the first pre-flight cell's stages at toy size; the commands run, per stage. Raise
    SweepError naming the failed stage, its first error line and its kept log."""
    point, seed = preflight_cells(sweep, points)[0]
    smoked = smoke_sweep(sweep)
    # A point's own evaluate overrides come after the sweep's options: the smoke's must win over both.
    point = replace(point, overrides={**point.overrides, "evaluate": [*point.overrides.get("evaluate", []),
                                                                        *SMOKE_EVAL.items()]})
    save_dir = Path(tempfile.mkdtemp(prefix="lift3dvla-smoke-"))
    commands: dict[str, list[str]] = {}
    start = time.time()
    try:
        run_trial_stages(smoked, point, seed, save_dir=save_dir, trial=0, trial_id=0, storage="", metrics={},
                         commands=commands, on_stage=lambda stage: log.info("smoke: %s of point %s, seed %d", stage,
                                                                              point.label, seed))
    except (StageFailed, RuntimeError) as error:
        raise SweepError(f"smoke run of point {point.label}, seed {seed}: {error}") from None
    shutil.rmtree(save_dir, ignore_errors=True)
    log.info("smoke: %s of point %s ran in %.0f s", " -> ".join(point.stages), point.label, time.time() - start)
    return commands
