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
    detail = lines[i + 1] if i + 1 < len(lines) else lines[i]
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


def run_lightning_cli(args: list[str]) -> LightningCLI:
    # Rendering (rollout callbacks, data collection) must be configured before MuJoCo loads.
    from lift3dvla.envs.rendering import configure_rendering

    configure_rendering()
    return LightningCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        parser_class=OneLineErrorParser,
        # From the console script the arguments are sys.argv's; LightningCLI warns when given both.
        args=None if args == sys.argv[1:] else args,
        save_config_kwargs={"overwrite": True},
    )
