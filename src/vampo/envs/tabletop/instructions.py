"""Language instructions: several paraphrases per task, with disjoint training and evaluation sets
(as CALVIN's training annotations and its `new_playtable_validation` instructions)."""

from __future__ import annotations

import numpy as np

from vampo.envs.tabletop.scene import BLOCK_NAMES
from vampo.envs.tabletop.tasks import TASKS, task_id

_BLOCK_TEMPLATES = {
    "rotate_{c}_block_right": (
        [
            "rotate the {c} block to the right",
            "turn the {c} block right",
            "grasp the {c} block and rotate it clockwise",
            "take the {c} block and turn it to the right",
            "rotate the {c} block clockwise",
        ],
        ["twist the {c} block to the right", "spin the {c} block clockwise"],
    ),
    "rotate_{c}_block_left": (
        [
            "rotate the {c} block to the left",
            "turn the {c} block left",
            "grasp the {c} block and rotate it counterclockwise",
            "take the {c} block and turn it to the left",
            "rotate the {c} block counterclockwise",
        ],
        ["twist the {c} block to the left", "spin the {c} block counterclockwise"],
    ),
    "push_{c}_block_right": (
        [
            "push the {c} block to the right",
            "slide the {c} block right",
            "push the {c} block towards the right",
            "move the {c} block to the right by pushing it",
            "nudge the {c} block rightwards",
        ],
        ["shove the {c} block to the right", "go push the {c} block right"],
    ),
    "push_{c}_block_left": (
        [
            "push the {c} block to the left",
            "slide the {c} block left",
            "push the {c} block towards the left",
            "move the {c} block to the left by pushing it",
            "nudge the {c} block leftwards",
        ],
        ["shove the {c} block to the left", "go push the {c} block left"],
    ),
    "lift_{c}_block_table": (
        [
            "lift the {c} block from the table",
            "pick up the {c} block",
            "grasp the {c} block on the table and lift it",
            "take the {c} block off the table",
            "raise the {c} block",
        ],
        ["pick the {c} block up from the table", "grab the {c} block and hold it up"],
    ),
    "lift_{c}_block_slider": (
        [
            "lift the {c} block from the cabinet",
            "pick up the {c} block in the sliding cabinet",
            "take the {c} block out of the cabinet",
            "grasp the {c} block on the shelf and lift it",
            "lift the {c} block out of the slider",
        ],
        ["get the {c} block from the cabinet", "pick the {c} block up from the shelf"],
    ),
    "lift_{c}_block_drawer": (
        [
            "lift the {c} block from the drawer",
            "pick up the {c} block in the drawer",
            "take the {c} block out of the drawer",
            "grasp the {c} block in the drawer and lift it",
            "remove the {c} block from the drawer",
        ],
        ["get the {c} block out of the drawer", "pick the {c} block up from inside the drawer"],
    ),
}
_TEMPLATES = {
    "place_in_slider": (
        ["place the block in the cabinet", "put the block on the shelf behind the sliding door",
         "store the block in the sliding cabinet", "drop the block into the cabinet",
         "put the grasped block in the slider"],
        ["set the block down inside the cabinet", "leave the block in the open cabinet"],
    ),
    "place_in_drawer": (
        ["place the block in the drawer", "put the block into the drawer", "drop the block in the drawer",
         "store the grasped block in the drawer", "put the object in the open drawer"],
        ["set the block down inside the drawer", "leave the block in the drawer"],
    ),
    "stack_block": (
        ["stack the block on top of another block", "put the block on the other block", "place the block onto a block",
         "build a tower of two blocks", "stack the blocks"],
        ["set the block on top of the other one", "make a stack with the blocks"],
    ),
    "unstack_block": (
        ["take the top block off the stack", "unstack the blocks", "remove the block from the top of the other block",
         "lift the upper block off the tower and put it on the table", "separate the stacked blocks"],
        ["break up the stack of blocks", "put the top block back on the table"],
    ),
    "open_drawer": (
        ["open the drawer", "pull the drawer open", "grasp the drawer handle and open it", "pull out the drawer",
         "slide the drawer open"],
        ["go open the drawer", "pull the handle to open the drawer"],
    ),
    "close_drawer": (
        ["close the drawer", "push the drawer closed", "grasp the drawer handle and close it", "push in the drawer",
         "slide the drawer shut"],
        ["go close the drawer", "push the handle to close the drawer"],
    ),
    "move_slider_left": (
        ["move the sliding door to the left", "slide the door to the left", "push the sliding door left",
         "grasp the door knob and slide it left", "move the slider to the left side"],
        ["shift the sliding door to the left", "pull the door of the cabinet to the left"],
    ),
    "move_slider_right": (
        ["move the sliding door to the right", "slide the door to the right", "push the sliding door right",
         "grasp the door knob and slide it right", "move the slider to the right side"],
        ["shift the sliding door to the right", "pull the door of the cabinet to the right"],
    ),
    "turn_on_led": (
        ["turn on the led", "press the button to turn on the green light", "switch on the led light",
         "push the button to light the led", "turn the green lamp on"],
        ["make the led light up", "activate the green light"],
    ),
    "turn_off_led": (
        ["turn off the led", "press the button to turn off the green light", "switch off the led light",
         "push the button to turn the led off", "turn the green lamp off"],
        ["make the led go dark", "deactivate the green light"],
    ),
    "turn_on_lightbulb": (
        ["turn on the light bulb", "move the switch to turn on the yellow bulb", "switch on the lamp",
         "slide the switch to light the bulb", "turn the yellow light on"],
        ["make the light bulb glow", "light up the yellow lamp"],
    ),
    "turn_off_lightbulb": (
        ["turn off the light bulb", "move the switch to turn off the yellow bulb", "switch off the lamp",
         "slide the switch to put out the bulb", "turn the yellow light off"],
        ["make the light bulb go dark", "put out the yellow lamp"],
    ),
}  # fmt: skip


def _build() -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    train, evals = {}, {}
    for pattern, (tr, ev) in _BLOCK_TEMPLATES.items():
        for c in BLOCK_NAMES:
            name = pattern.format(c=c)
            train[name] = [s.format(c=c) for s in tr]
            evals[name] = [s.format(c=c) for s in ev]
    for name, (tr, ev) in _TEMPLATES.items():
        train[name], evals[name] = list(tr), list(ev)
    return {t: train[t] for t in TASKS}, {t: evals[t] for t in TASKS}


TRAIN_INSTRUCTIONS, EVAL_INSTRUCTIONS = _build()


def instructions(task: str, split: str = "train") -> list[str]:
    """All paraphrases of `task` in the "train" or "eval" set."""
    task_id(task)
    if split not in ("train", "eval"):
        raise ValueError(f"instruction split must be 'train' or 'eval', got {split!r}")
    return list((TRAIN_INSTRUCTIONS if split == "train" else EVAL_INSTRUCTIONS)[task])


def sample_instruction(task: str, rng: np.random.Generator, split: str = "train") -> str:
    options = instructions(task, split)
    return options[int(rng.integers(len(options)))]


def eval_instruction(task: str, paraphrases: str = "eval") -> str:
    """The fixed instruction a policy is told for a task: the first of its "eval" paraphrases (CALVIN evaluates with
    one unseen sentence per task) or, as a diagnostic (`env.paraphrases=train`), of its training ones."""
    return instructions(task, paraphrases)[0]
