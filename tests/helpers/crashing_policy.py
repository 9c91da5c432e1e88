"""A policy that kills its own process when asked to act on one instruction: the rollout worker dies
mid-episode, as a segfaulting renderer would (tests/test_policy.py)."""

from __future__ import annotations

import os

from lift3dvla.training import SingleTaskPolicy


class CrashingPolicy(SingleTaskPolicy):
    def act(self, observation):
        if observation.get("instruction") == os.environ.get("LIFT3DVLA_CRASH_INSTRUCTION"):
            os._exit(3)
        return super().act(observation)
