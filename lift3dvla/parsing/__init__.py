"""What the ``lift3dvla`` command (``cli/``) and the sweeps' checks (``sweeps/``) share, kept below both
so that the sweeps never import the command: here which errors are one-line setting errors, the
parser of our own commands and ``lift3dvla eval``'s options (the sweeps check an evaluate stage's
options against them); in ``parsing.lightning`` ``lift3dvla fit``'s LightningCLI (also
parse-only, for the sweeps' override check). This module imports no Lightning, so commands start fast.
"""

from __future__ import annotations

import argparse
import os
import sys


def debug_enabled() -> bool:
    """LIFT3DVLA_DEBUG=1: show tracebacks instead of one-line messages."""
    return os.environ.get("LIFT3DVLA_DEBUG", "") not in ("", "0")


def setting_errors() -> tuple[type[Exception], ...]:
    """The errors of our checks of settings, data and files: one line and exit code 2, not a traceback."""
    from lift3dvla.data.store import StoreError

    return (ValueError, FileNotFoundError, FileExistsError, StoreError)


def innermost_error(error: BaseException) -> BaseException:
    """The error an ``__init__`` raised, out of jsonargparse's wrapping of it."""
    ours = setting_errors()
    while isinstance(error.__cause__, ours):
        error = error.__cause__
    return error


class OneLineArgumentParser(argparse.ArgumentParser):
    """``parser.error`` prints ``<prog>: <message>; `<prog> --help` lists the options`` and exits 2
    (argparse's own prints the whole usage first); LIFT3DVLA_DEBUG=1 keeps argparse's."""

    def error(self, message: str):
        if debug_enabled():
            super().error(message)
        print(f"{self.prog}: {message}; `{self.prog} --help` lists the options", file=sys.stderr)
        self.exit(2)


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers >= 0, e.g. 0,1,2; got {text!r}")
    return seeds


def build_eval_parser() -> argparse.ArgumentParser:
    """``lift3dvla eval``'s options (``lift3dvla/cli/eval.py`` runs them)."""
    parser = OneLineArgumentParser(prog="lift3dvla eval", description="Evaluate a policy checkpoint in MetaWorld.")
    parser.add_argument("--ckpt", required=True, help="policy checkpoint (.ckpt) written by lift3dvla fit")
    parser.add_argument("--tasks", default=None, help="comma list of tasks or 'paper13' (default: the policy's training tasks)")
    parser.add_argument("--episodes", type=int, default=25, help="rollouts per task and seed (default 25)")
    parser.add_argument("--seeds", type=_seeds, default=[0], help="evaluation seeds, e.g. 0,1,2 (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (0: in this process; default 2)")
    parser.add_argument("--max-steps", type=int, default=200, help="episode length limit (default 200)")
    parser.add_argument("--out", default="eval.json", help="output JSON file (default eval.json)")
    parser.add_argument("--video-dir", default=None, help="write the first episode of each task as a GIF here")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--allow-untrained-tasks", action="store_true",
                        help="roll out tasks the policy was not trained on (refused without it)")
    return parser
