"""Loaded at start-up by Python processes whose PYTHONPATH names this folder (tests/test_policy.py):
a policy asked to act on the instruction in LIFT3DVLA_CRASH_INSTRUCTION kills its own process, so a
rollout worker dies mid-episode as a segfaulting renderer would.

It patches ``lift3dvla.policies.base`` only when a process imports it (an import hook): importing
it here would import torch in every Python process started with this PYTHONPATH, including those
torch itself starts, each starting more.
"""

import importlib.abc
import importlib.machinery
import os
import sys

TARGET = "lift3dvla.policies.base"


def _patch(module) -> None:
    act = module.Policy.act

    def act_or_die(self, observation):
        if observation.get("instruction") == os.environ["LIFT3DVLA_CRASH_INSTRUCTION"]:
            os._exit(3)
        return act(self, observation)

    module.Policy.act = act_or_die


class _PatchOnImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != TARGET:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        load = spec.loader.exec_module

        def exec_module(module):
            load(module)
            _patch(module)

        spec.loader.exec_module = exec_module
        return spec


if os.environ.get("LIFT3DVLA_CRASH_INSTRUCTION"):
    sys.meta_path.insert(0, _PatchOnImport())
