"""The ``lift3dvla`` console script.

``fit``, ``validate``, ``test`` and ``predict`` go to LightningCLI (configs, ``--print_config``,
dotted overrides); ``collect``, ``import``, ``eval``, ``probe``, ``sweep`` and ``sweep-report`` are ours, each a function
``main(argv)`` (``module:function`` names another one).
"""

from __future__ import annotations

import importlib
import sys

from lift3dvla.parsing import debug_enabled, innermost_error, setting_errors
from lift3dvla.errors import first_line

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")
# subcommand -> "module" with ``main(argv: list[str]) -> int`` (or "module:function").
OWN_COMMANDS = {
    "collect": "lift3dvla.cli.collect",
    "import": "lift3dvla.cli.importer",
    "eval": "lift3dvla.cli.eval",
    "probe": "lift3dvla.cli.probe",
    "sweep": "lift3dvla.cli.sweep",
    "sweep-report": "lift3dvla.cli.sweep:report_main",
}

USAGE = f"""usage: lift3dvla <command> [options]

commands:
  {', '.join(LIGHTNING_COMMANDS):<28} train / evaluate with LightningCLI: lift3dvla fit -c config.yaml
  collect                      record MetaWorld demonstrations with point clouds
  import                       your own RGB-D episodes or point clouds (HDF5) into a demonstration store
  eval                         roll out a policy checkpoint in MetaWorld, write eval.json
  probe                        linear probe of a frozen encoder's features: R^2 of hand, object and goal positions
  sweep                        run an Optuna sweep file (sweeps/*.yaml): trials of pretrain / finetune / eval
  sweep-report                 a sweep's mean, std and intervals per point beside the paper's numbers, as CSV

`lift3dvla <command> --help` shows the command's options."""


def main(argv: list[str] | None = None) -> int:
    """Run ``lift3dvla <argv>``; its exit code, also where a parser exits itself (``--help``, a bad
    option), so callers in Python (the tests, ``scripts/import_example.py``) read one code either way."""
    try:
        return _run(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as exit_:
        if exit_.code is None or isinstance(exit_.code, int):
            return exit_.code or 0
        print(exit_.code, file=sys.stderr)  # sys.exit("message"): the interpreter prints it and exits 1
        return 1


def _run(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in (*LIGHTNING_COMMANDS, *OWN_COMMANDS):
        allowed = ", ".join([*LIGHTNING_COMMANDS, *OWN_COMMANDS])
        print(f"lift3dvla: unknown command {command!r}; allowed: {allowed}\n\n{USAGE}", file=sys.stderr)
        return 2
    try:
        if command in LIGHTNING_COMMANDS:
            from lift3dvla.parsing.lightning import run_lightning_cli

            run_lightning_cli([command, *rest])
            return 0
        module, _, function = OWN_COMMANDS[command].partition(":")
        return int(getattr(importlib.import_module(module), function or "main")(rest) or 0)
    except setting_errors() as error:  # what a command's own checks did not turn into a message
        if debug_enabled():
            raise
        print(f"lift3dvla {command}: {first_line(innermost_error(error))} (LIFT3DVLA_DEBUG=1 shows the traceback)",
              file=sys.stderr)
        return 2
