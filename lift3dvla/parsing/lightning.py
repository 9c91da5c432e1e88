"""``lift3dvla fit``'s LightningCLI: one-line parse errors, a ``--ckpt_path`` read safely first, and a
parse-only run for the sweeps' override check."""

from __future__ import annotations

import contextlib
import io
import sys
import warnings
from pathlib import Path

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from lift3dvla.parsing import debug_enabled


def condensed_parse_error(message: str) -> str:
    """jsonargparse's nested message ("Parser key "model": ... Parser key "pooling": Expected ...") ->
    its innermost field and what is wrong with it, on one line."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    keys = [i for i, line in enumerate(lines) if line.startswith('Parser key "')]
    if not keys:
        return lines[0] if lines else message
    i = keys[-1]
    field = lines[i].removeprefix('Parser key "').split('"', 1)[0]
    # below the innermost key, a class's own complaint ("Option 'x' is not accepted") says more than
    # "Does not validate against any of the Union subtypes"
    problems = [j for j, line in enumerate(lines) if j > i and line.startswith("- Problem with given class_path")]
    j = problems[0] + 1 if problems and problems[0] + 1 < len(lines) else i + 1
    detail = lines[j] if j < len(lines) else lines[i]
    return f"{field}: {detail}"


class OneLineErrorParser(LightningArgumentParser):
    """Parse errors as one line naming the field (not a 50-line usage first); LIFT3DVLA_DEBUG=1 keeps
    jsonargparse's full report."""

    def error(self, message: str, ex: Exception | None = None):
        if debug_enabled() or not self.exit_on_error:
            return super().error(message, ex)
        command = self.prog.split()[-1] if self.prog else "fit"
        print(f"lift3dvla {command}: {condensed_parse_error(message)}; `lift3dvla {command} --help` lists the options",
              file=sys.stderr)
        self.exit(2)


class CheckedLightningCLI(LightningCLI):
    """LightningCLI that builds a policy for the data's sizes, and reads a ``--ckpt_path`` file safely
    first, so a damaged or crafted checkpoint is one line naming it (``read_weights_file``), not an
    unpickling traceback.

    The policies' ``state_dim`` and ``action_dim`` are the data module's (``ActionChunkDataModule``
    reads them from its stores' layouts), given to the model when both are instantiated; a model or
    data module without them (GC-MAE's) is left alone."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for size in ("state_dim", "action_dim"):
            parser.link_arguments(f"data.{size}", f"model.init_args.{size}", apply_on="instantiate")

    def _parse_ckpt_path(self) -> None:
        # LightningCLI's own hook: it torch.loads the file at start-up and parses its hyperparameters as
        # model arguments; a policy checkpoint written before #16 has them in the old form.
        from lift3dvla.models.files import read_weights_file
        from lift3dvla.policies.checkpoint import is_legacy, upgrade_checkpoint

        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path == "last":
            resume_logger_version(self.config[subcommand])
        elif ckpt_path and ckpt_path not in ("best", "hpc") and not str(ckpt_path).startswith("registry"):
            checkpoint = read_weights_file(ckpt_path, "checkpoint --ckpt_path")
            if is_legacy(checkpoint):
                self._parse_hyperparameters(upgrade_checkpoint(checkpoint, ckpt_path)["hyper_parameters"])
                return
        super()._parse_ckpt_path()

    def _parse_hyperparameters(self, hparams: dict) -> None:
        """What LightningCLI's ``_parse_ckpt_path`` does with a checkpoint's hyperparameters."""
        hparams = {k: v for k, v in hparams.items() if k != "_instantiator"}
        if "_class_path" in hparams:
            hparams = {"class_path": hparams.pop("_class_path"), "dict_kwargs": hparams}
        self.config = self.parser.parse_object({self.config.subcommand: {"model": hparams}}, self.config)


VERSIONED_LOGGERS = ("lightning.pytorch.loggers.TensorBoardLogger", "lightning.pytorch.loggers.CSVLogger")


def resume_logger_version(config) -> None:
    """``--ckpt_path last`` with a logger that numbers its runs (``version: null``): pin the version to
    the newest ``version_<n>`` that holds a ``checkpoints/last.ckpt``, so the rerun of the same command
    resumes that run and logs into it. Lightning looks for ``last.ckpt`` in the new run's own (empty)
    ``version_<n+1>`` and starts from scratch, with only a warning."""
    logger = config.get("trainer", {}).get("logger")
    init = getattr(logger, "init_args", None)
    if getattr(logger, "class_path", None) not in VERSIONED_LOGGERS or init is None or init.get("version") is not None:
        return
    name = init.get("name")
    root = Path(init.get("save_dir") or ".") / ("" if name is None else name)  # the logger's own default is lightning_logs
    runs = [(int(d.name.removeprefix("version_")), d) for d in root.glob("version_*")
            if d.name.removeprefix("version_").isdigit() and (d / "checkpoints/last.ckpt").is_file()]
    if runs:
        number, run_dir = max(runs)
        init["version"] = number
        print(f"lift3dvla: --ckpt_path last resumes {run_dir} (its checkpoints/last.ckpt)", file=sys.stderr)


def run_lightning_cli(args: list[str], cli_class: type[LightningCLI] | None = None, **kwargs) -> LightningCLI:
    """``lift3dvla fit ...``; the sweep's pre-flight builds a trial's stage through here too (a
    ``cli_class`` of its own, ``run=False`` among ``kwargs``), and ``parse_fit`` parses one."""
    # Rendering (rollout callbacks, data collection) must be configured before MuJoCo loads.
    from lift3dvla.envs.rendering import configure_rendering

    configure_rendering()
    return (cli_class or CheckedLightningCLI)(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        parser_class=OneLineErrorParser,
        # From the console script the arguments are sys.argv's; LightningCLI warns when given both.
        args=None if args == sys.argv[1:] else args,
        save_config_kwargs={"overwrite": True},
        **kwargs,
    )


class _ParseOnly(CheckedLightningCLI):
    def instantiate_classes(self) -> None:  # parse and check types only
        pass

    def _set_seed(self) -> None:
        pass


def parse_fit(args: list[str]) -> str | None:
    """jsonargparse's complaint about ``fit`` arguments (without the subcommand: configs and overrides),
    or None when they parse; no class is instantiated."""
    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # LightningCLI's note on args given beside sys.argv
            run_lightning_cli(args, cli_class=_ParseOnly, run=False, parser_kwargs={"exit_on_error": False})
    except (Exception, SystemExit) as error:  # jsonargparse's ArgumentError, or an exit from a bad config file
        return str(error).strip() or repr(error)
    return None
