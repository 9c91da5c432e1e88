"""LightningCLI entry point: any LightningModule / LightningDataModule by class path or config."""

from __future__ import annotations

import sys

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI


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
        from lift3dvla.cli import debug_enabled

        if debug_enabled() or not self.exit_on_error:
            return super().error(message, ex)
        command = self.prog.split()[-1] if self.prog else "fit"
        print(f"lift3dvla {command}: {condensed_parse_error(message)}; `lift3dvla {command} --help` lists the options",
              file=sys.stderr)
        self.exit(2)


class CheckedLightningCLI(LightningCLI):
    """LightningCLI that reads a ``--ckpt_path`` file safely first, so a damaged or crafted checkpoint is
    one line naming it (``read_weights_file``), not an unpickling traceback."""

    def _parse_ckpt_path(self) -> None:
        # LightningCLI's own hook: it torch.loads the file at start-up (for its hyperparameters).
        from lift3dvla.models.files import read_weights_file

        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and ckpt_path not in ("last", "best", "hpc") and not str(ckpt_path).startswith("registry"):
            read_weights_file(ckpt_path, "checkpoint --ckpt_path")
        super()._parse_ckpt_path()


def run_lightning_cli(args: list[str], cli_class: type[LightningCLI] | None = None, **kwargs) -> LightningCLI:
    """``lift3dvla fit ...``; the sweep's pre-flight builds a trial's stage through here too (a
    ``cli_class`` of its own, ``run=False`` among ``kwargs``)."""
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
