"""MetaWorld v3 task names, the paper's 13-task set, language instructions and seed ranges.

Names are written without the ``-v3`` suffix (``drawer-open``); ``resolve_tasks`` accepts either.
This module imports no simulator, so task lists can be checked before anything heavy loads.
"""

from __future__ import annotations

# The 13 MetaWorld tasks of the paper's single-task table (METHOD.md).
PAPER13: tuple[str, ...] = (
    "assembly",
    "bin-picking",
    "box-close",
    "button-press",
    "dial-turn",
    "drawer-open",
    "hammer",
    "hand-insert",
    "peg-unplug-side",
    "push-wall",
    "reach",
    "shelf-place",
    "sweep-into",
)

# One hand-written instruction per MetaWorld v3 task (the multi-task policy's language input).
INSTRUCTIONS: dict[str, str] = {
    "assembly": "pick up the nut and place it onto the peg",
    "basketball": "pick up the basketball and dunk it into the hoop",
    "bin-picking": "pick up the cube from the left bin and place it into the right bin",
    "box-close": "pick up the lid and put it on the box to close it",
    "button-press-topdown": "press the button down from the top",
    "button-press-topdown-wall": "press the button down from the top, reaching over the wall",
    "button-press": "press the button from the front",
    "button-press-wall": "press the button from the front, reaching around the wall",
    "coffee-button": "press the button on the coffee machine",
    "coffee-pull": "pull the coffee mug out from under the machine",
    "coffee-push": "push the coffee mug under the coffee machine",
    "dial-turn": "rotate the dial a full turn",
    "disassemble": "pick the nut up and off the peg",
    "door-close": "push the door closed",
    "door-lock": "turn the lock on the door to lock it",
    "door-open": "pull the door open by its handle",
    "door-unlock": "turn the lock on the door to unlock it",
    "hand-insert": "move the gripper into the hole in the table",
    "drawer-close": "push the drawer closed",
    "drawer-open": "pull the drawer open by its handle",
    "faucet-open": "rotate the faucet handle to open the faucet",
    "faucet-close": "rotate the faucet handle to close the faucet",
    "hammer": "pick up the hammer and hammer the nail into the wall",
    "handle-press-side": "press the handle down from the side",
    "handle-press": "press the handle down",
    "handle-pull-side": "pull the handle up from the side",
    "handle-pull": "pull the handle up",
    "lever-pull": "pull the lever up",
    "pick-place-wall": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole": "pick the peg up out of the hole",
    "pick-place": "pick up the puck and place it at the goal",
    "plate-slide": "slide the plate into the cabinet",
    "plate-slide-side": "slide the plate sideways into the cabinet",
    "plate-slide-back": "slide the plate back out of the cabinet",
    "plate-slide-back-side": "slide the plate sideways back out of the cabinet",
    "peg-insert-side": "insert the peg into the hole from the side",
    "peg-unplug-side": "pull the peg out of the socket sideways",
    "soccer": "kick the soccer ball into the goal",
    "stick-push": "grasp the stick and use it to push the thermos to the goal",
    "stick-pull": "grasp the stick and use it to pull the thermos to the goal",
    "push": "push the puck to the goal",
    "push-wall": "push the puck around the wall to the goal",
    "push-back": "push the puck back to the goal",
    "reach": "reach the goal position with the gripper",
    "reach-wall": "reach the goal position on the other side of the wall",
    "shelf-place": "pick up the puck and place it on the shelf",
    "sweep-into": "sweep the puck into the hole",
    "sweep": "sweep the puck off the table",
    "window-open": "slide the window open",
    "window-close": "slide the window closed",
}

# Every MetaWorld v3 task (the keys of metaworld.env_dict.ALL_V3_ENVIRONMENTS, less "-v3";
# tests check the two lists agree).
ALL_TASKS: tuple[str, ...] = tuple(INSTRUCTIONS)

# Demonstrations use seeds ``--seed`` (default 0) + attempt index; evaluation rollouts use seeds from
# EVAL_SEED_OFFSET on, so a policy is never evaluated on the initial states it was trained on.
EVAL_SEED_OFFSET = 100_000

_SUFFIX = "-v3"


def _strip(name: str) -> str:
    name = name.strip()
    return name[: -len(_SUFFIX)] if name.endswith(_SUFFIX) else name


def resolve_tasks(spec: str | list[str] | tuple[str, ...]) -> list[str]:
    """Task names from ``"paper13"``, ``"all"``, a comma list or a list (``-v3`` optional), in order,
    without duplicates. Unknown names raise ValueError listing the valid ones."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    tasks: list[str] = []
    for item in items:
        name = _strip(item)
        if not name:
            continue
        expanded = PAPER13 if name == "paper13" else ALL_TASKS if name == "all" else (name,)
        for task in expanded:
            if task not in INSTRUCTIONS:
                raise ValueError(
                    f"unknown MetaWorld task {item.strip()!r}; valid names: 'paper13', 'all', "
                    f"or any of {', '.join(ALL_TASKS)}"
                )
            if task not in tasks:
                tasks.append(task)
    if not tasks:
        raise ValueError(f"no task given in {spec!r}; use 'paper13', 'all' or names such as 'reach,drawer-open'")
    return tasks


def instruction(task: str) -> str:
    """The natural-language instruction of one task (``-v3`` optional)."""
    return INSTRUCTIONS[resolve_tasks([task])[0]]


def metaworld_name(task: str) -> str:
    """MetaWorld's own environment name, e.g. ``drawer-open`` -> ``drawer-open-v3``."""
    return resolve_tasks([task])[0] + _SUFFIX
