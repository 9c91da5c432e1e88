"""The pre-flight: before any trial (and with ``--dry-run``), build what the trials' fit stages build,
without training, so that a setting refused only when its object is built (a value out of range,
``execute_steps`` above ``horizon``, a ``data_dir`` or task store that is not there) stops the sweep
with one line instead of failing every trial after its pretraining.

For the first (point, seed) cell of each distinct stage list, each fit stage goes the trial's own
way, in this process: ``lift3dvla fit``'s LightningCLI (``run_lightning_cli``) parses the trial's
arguments (``fit_args``) and instantiates the model, the datamodule, the trainer and its callbacks;
``trainer.fit`` then runs up to its first step, through the datamodule's setup against the data,
the callbacks' and the model's setup (the model-against-data checks) and the optimizers, and a
callback stops it at ``on_fit_start``. Logs go to a temporary directory, removed afterwards.

Not checked, and why:

- what training makes of the weights: fine-tuning's ``encoder_path`` (the pretrained ``encoder.pt``)
  is the untrained encoder of the pre-flight's own pretrain model, exported as EncoderExport does,
  so its architecture, file format, LoRA and workspace are checked against the policy's settings;
- the trainer's hardware (accelerator, devices, nodes, strategy): the pre-flight builds on one CPU
  device, so that it neither holds a GPU the trials need nor launches DDP processes;
- the OptunaPruning callback: it attaches to the trial in the storage, which the pre-flight does not
  open (a dry run writes nothing); its arguments are the runner's own;
- the evaluate stage: it needs the fine-tuned checkpoint; ``validate`` parses its options;
- the other cells: a value only one later point has (mask_ratio 1.0 as the grid's third point) is
  parsed by ``validate`` and built when its trial runs;
- anything past the first step: shapes inside a step, memory, time.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import re
import tempfile
import time
import traceback
import warnings
from argparse import ArgumentError
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

from lightning.pytorch import Callback

from lift3dvla.parsing import debug_enabled, innermost_error, setting_errors
from lift3dvla.parsing.lightning import CheckedLightningCLI, condensed_parse_error, run_lightning_cli
from lift3dvla.errors import first_line
from lift3dvla.sweeps.spec import Point, Sweep, SweepError
from lift3dvla.sweeps.stages import fit_args

log = logging.getLogger(__name__)
ON_ONE_CPU = ["--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.num_nodes=1", "--trainer.strategy=auto"]
ENCODER_STAND_IN = "<pretrain>/checkpoints/encoder.pt"  # how a message names the stand-in encoder file


class _Ready(Exception):
    """The fit got as far as its first step: everything it needs was built."""


class _StopAtFirstStep(Callback):
    def on_fit_start(self, trainer, pl_module) -> None:
        raise _Ready


def preflight_cells(sweep: Sweep, points: list[Point]) -> list[tuple[Point, int]]:
    """The first cell this run takes of each distinct stage list (TPE: its example point, first seed)."""
    cells = sweep.cells() if sweep.sampler["name"] == "grid" else [(points[0], sweep.seeds[0])]
    first: dict[tuple[str, ...], tuple[Point, int]] = {}
    for point, seed in cells:
        first.setdefault(point.stages, (point, seed))
    return list(first.values())


def preflight(sweep: Sweep, points: list[Point]) -> None:
    """Build every fit stage of ``preflight_cells``; raise SweepError ``<stage>.<field>: <what is wrong>``
    for the first that cannot be built."""
    logging.getLogger("lightning.fabric.utilities.seed").setLevel(logging.WARNING)
    checked = replace(sweep, pruner=None)  # no OptunaPruning (see the notes above)
    start = time.time()
    cells = preflight_cells(sweep, points)
    with tempfile.TemporaryDirectory(prefix="lift3dvla-preflight-") as tmp:
        for n, (point, seed) in enumerate(cells):
            where = f"pre-flight of point {point.label}, seed {seed}"
            encoder = None
            for stage in (s for s in point.stages if s != "evaluate"):
                args = fit_args(checked, point, stage, seed=seed, save_dir=tmp, trial=n, trial_id=0, encoder=encoder)
                cli = build_stage(stage, args[1:] + ON_ONE_CPU, where, {encoder: ENCODER_STAND_IN} if encoder else {})
                _check_outputs(stage, point, cli, where)
                if stage == "pretrain":
                    encoder = str(Path(tmp) / f"trial_{n}" / "encoder.pt")
                    Path(encoder).parent.mkdir(parents=True, exist_ok=True)
                    cli.model.encoder.save_export(encoder)
    log.info("pre-flight: %s built in %.0f s", "; ".join(
        f"{'+'.join(s for s in p.stages if s != 'evaluate')} of point {p.label}" for p, _ in cells), time.time() - start)


def build_stage(stage: str, args: list[str], where: str, stand_ins: dict[str, str]):
    """``lift3dvla fit <args>`` built and set up, stopped before its first step; the LightningCLI."""
    seen: dict[str, Any] = {"config": {}, "built": {}}

    class PreflightCLI(CheckedLightningCLI):
        def before_instantiate_classes(self) -> None:
            seen["config"] = self.config.as_dict()

    debug = "; LIFT3DVLA_DEBUG=1 shows the traceback"
    try:
        with _quiet():
            cli = run_lightning_cli(args, cli_class=PreflightCLI, run=False, parser_kwargs={"exit_on_error": False})
            seen["built"] = _built_objects(cli)
            cli.trainer.callbacks.insert(0, _StopAtFirstStep())
            cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    except _Ready:
        return cli
    except ArgumentError as error:  # ``validate`` parsed these arguments already; a stand-in may still differ
        if debug_enabled():
            raise
        raise SweepError(f"{stage}.{condensed_parse_error(str(error))} ({where}{debug})") from None
    except Exception as error:  # whatever stops the build would stop the trial
        if debug_enabled():
            raise
        field = failing_field(error, seen["config"], seen["built"])
        raise SweepError(f"{stage}{'.' + field if field else ''}: {_what(error, stand_ins)} ({where}{debug})") from None
    raise SweepError(f"{stage}: the pre-flight's fit ended without reaching on_fit_start ({where})")


def _check_outputs(stage: str, point: Point, cli, where: str) -> None:
    """What the runner reads after the stage (``run_trial_stages``), asked of its config up front."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    from lift3dvla.callbacks import EncoderExport

    callbacks = cli.trainer.callbacks
    if stage == "pretrain" and not hasattr(getattr(cli.model, "encoder", None), "save_export"):
        raise SweepError(f"pretrain.model: {type(cli.model).__name__} has no encoder to export for fine-tuning ({where})")
    if stage == "pretrain" and not any(isinstance(c, EncoderExport) for c in callbacks):
        raise SweepError(f"pretrain.trainer.callbacks: no lift3dvla.callbacks.EncoderExport, so no encoder.pt for the "
                         f"trial to read ({where})")
    if stage == "finetune" and "evaluate" in point.stages and not any(
            isinstance(c, ModelCheckpoint) and c.save_last for c in callbacks):
        raise SweepError(f"finetune.trainer.callbacks: no ModelCheckpoint with save_last, so no last.ckpt for the "
                         f"evaluate stage ({where})")


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Lightning's start-up notes and warnings stay out of the sweep's output."""
    previous = logging.root.manager.disable
    logging.disable(logging.INFO)  # Lightning's loggers have handlers and levels of their own
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(previous)


def _built_objects(cli) -> dict[int, str]:
    """id -> config key of the top-level objects, for errors their setup raises."""
    built = {id(cli.model): "model", id(cli.datamodule): "data"}
    callbacks = cli.config_init.get("trainer.callbacks") or []
    for i, callback in enumerate(callbacks if isinstance(callbacks, list) else [callbacks]):
        built[id(callback)] = f"trainer.callbacks[{i}]"
    return built


def _class_entries(value: Any, key: str = "") -> dict[str, tuple[type | None, dict]]:
    """Every ``{class_path, init_args}`` of a parsed config: key -> (the class, its init_args)."""
    entries: dict[str, tuple[type | None, dict]] = {}
    if isinstance(value, dict) and isinstance(value.get("class_path"), str):
        init_args = value.get("init_args") or {}
        entries[key] = (_import(value["class_path"]), init_args)
        entries.update(_class_entries(init_args, f"{key}.init_args"))
    elif isinstance(value, dict):
        for name, item in value.items():
            entries.update(_class_entries(item, f"{key}.{name}" if key else str(name)))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            entries.update(_class_entries(item, f"{key}[{i}]"))
    return entries


def _import(class_path: str) -> type | None:
    module, _, name = class_path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None


def failing_field(error: BaseException, config: dict, built: dict[int, str]) -> str | None:
    """The config field an error is about: the key of the configured object whose code raised it (the
    innermost traceback frame whose ``self`` is the model, the datamodule, a callback or a nested class
    such as the encoder), then the init argument its message names first (a path value counts), e.g.
    ``model.init_args.execute_steps`` or ``data.init_args.data_dir``. None when no frame is ours."""
    entries = _class_entries(config)
    chain, cause = [], error
    while cause is not None and cause not in chain:  # jsonargparse wraps the error an __init__ raised
        chain.append(cause)
        cause = cause.__cause__
    key = None
    for link in chain:  # outer to inner: each cause was raised deeper than its wrapper
        for frame, _ in traceback.walk_tb(link.__traceback__):
            owner = frame.f_locals.get("self")
            if owner is None:
                continue
            found = built.get(id(owner)) or next((k for k, (cls, _) in entries.items() if cls is type(owner)), None)
            key = found or key
    if key is None:
        return None
    arg = _named_arg(str(innermost_error(error)), entries.get(key, (None, {}))[1])
    return f"{key}.init_args.{arg}" if arg else key


def _named_arg(message: str, init_args: dict) -> str | None:
    """The init argument a message names first: by name (``execute_steps must be ...``, ``horizon=4``;
    a plain word such as ``encoder`` only before ``=``, ``:`` or ``must``), else by a path value
    (``runs/data/reach.zarr is not a zarr store`` for ``data_dir: runs/data``)."""
    by_name, by_value = [], []
    for name, value in init_args.items():
        after = r"(?!\w)" if "_" in str(name) else r"(?=\s*[=:]|\s+must\b)"
        match = re.search(rf"(?<![\w.]){re.escape(str(name))}{after}", message)
        if match:
            by_name.append((match.start(), name))
        elif isinstance(value, str) and ("/" in value or "." in value) and value in message:
            by_value.append((message.index(value), name))
    found = sorted(by_name) or sorted(by_value)
    return found[0][1] if found else None


def _what(error: BaseException, stand_ins: dict[str, str]) -> str:
    """The first line of the error an ``__init__`` or setup raised, as ``lift3dvla fit`` shows it."""
    inner = innermost_error(error)
    text = first_line(inner)
    for path, name in stand_ins.items():
        text = text.replace(path, name)
    return text if isinstance(inner, setting_errors()) else f"{type(inner).__name__}: {text}"
