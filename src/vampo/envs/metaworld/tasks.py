"""MetaWorld v3 task names, the named task sets (MT10, MT50) and one instruction sentence per task.

The names and the MT10 membership are MetaWorld's own (`metaworld.env_dict.ALL_V3_ENVIRONMENTS`, `MT10_V3`);
a test checks them against the installed package. This module imports nothing from MuJoCo.
"""

from __future__ import annotations

from collections.abc import Sequence

# One natural instruction per task, written from what the scene shows (MetaWorld paper, appendix task list).
TASK_DESCRIPTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the ball and dunk it into the basket",
    "bin-picking-v3": "pick the puck out of one bin and place it into the other bin",
    "box-close-v3": "pick up the lid and put it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button forward",
    "button-press-wall-v3": "reach past the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial half a turn",
    "disassemble-v3": "pick the nut up off the peg",
    "door-close-v3": "push the door closed",
    "door-lock-v3": "turn the lock down to lock the door",
    "door-open-v3": "pull the door open",
    "door-unlock-v3": "turn the lock up to unlock the door",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "turn the faucet handle to open the faucet",
    "faucet-close-v3": "turn the faucet handle to close the faucet",
    "hammer-v3": "pick up the hammer and hit the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the target behind the wall",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the target",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "pull the peg out of the socket sideways",
    "soccer-v3": "push the ball into the goal",
    "stick-push-v3": "grasp the stick and push the bottle to the target with it",
    "stick-pull-v3": "grasp the stick and pull the bottle to the target with it",
    "push-v3": "push the puck to the target",
    "push-wall-v3": "push the puck around the wall to the target",
    "push-back-v3": "push the puck back to the target",
    "reach-v3": "reach the red target",
    "reach-wall-v3": "reach over the wall to the red target",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

MT50: tuple[str, ...] = tuple(TASK_DESCRIPTIONS)  # all 50 v3 tasks, in MetaWorld's order
MT10: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
TASK_SETS: dict[str, tuple[str, ...]] = {"mt10": MT10, "mt50": MT50}


def instruction(task: str) -> str:
    """The instruction sentence of a MetaWorld task."""
    try:
        return TASK_DESCRIPTIONS[task]
    except KeyError:
        raise ValueError(f"unknown MetaWorld task {task!r} (known: {', '.join(MT50)})") from None


def task_index(task: str) -> int:
    """Position of a task in MetaWorld's list of 50 (stable; used to derive episode seeds)."""
    instruction(task)
    return MT50.index(task)


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """`"mt10"`, `"mt50"`, `"reach-v3,push-v3"` or a list of names/set names → task names (order kept, no repeats)."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in (s.strip() for s in items):
        if not item:
            continue
        names = TASK_SETS.get(item.lower())
        if names is None:
            name = item if item.endswith("-v3") else f"{item}-v3"  # "reach" is accepted for "reach-v3"
            if name not in TASK_DESCRIPTIONS:
                known = ", ".join(MT50)
                raise ValueError(f"tasks: unknown MetaWorld task or set {item!r} (sets: mt10, mt50; tasks: {known})")
            names = (name,)
        out += [n for n in names if n not in out]
    if not out:
        raise ValueError(f"tasks: no MetaWorld task in {spec!r}")
    return out
