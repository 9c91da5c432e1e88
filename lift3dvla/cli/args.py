"""The argument parser of our own commands: a bad option is one line, not a usage dump."""

from __future__ import annotations

import argparse
import sys


class OneLineArgumentParser(argparse.ArgumentParser):
    """``parser.error`` prints ``<prog>: <message>; `<prog> --help` lists the options`` and exits 2
    (argparse's own prints the whole usage first); LIFT3DVLA_DEBUG=1 keeps argparse's."""

    def error(self, message: str):
        from lift3dvla.cli import debug_enabled

        if debug_enabled():
            super().error(message)
        print(f"{self.prog}: {message}; `{self.prog} --help` lists the options", file=sys.stderr)
        self.exit(2)
