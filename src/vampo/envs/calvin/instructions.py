"""Instructions for CALVIN's 34 tasks in vampo's own words, used when CALVIN's are not at hand.

CALVIN evaluates each subtask with the first sentence of its `new_playtable_validation.yaml` (calvin_models); that
file is used whenever calvin_agent is installed or `env.annotations` names it. Without it a policy is told these
sentences: a policy trained on CALVIN's own annotations may score lower with them, so a run says which were used
(`instructions` in results.json). `TRAIN_INSTRUCTIONS` are the phrasings recorded into generated datasets.
"""

from __future__ import annotations

import numpy as np

from vampo.envs.calvin.sequences import TASKS

_COLOURS = ("red", "blue", "pink")


def _block_tasks() -> dict[str, tuple[str, ...]]:
    out: dict[str, tuple[str, ...]] = {}
    for c in _COLOURS:
        out[f"rotate_{c}_block_right"] = (f"turn the {c} block clockwise", f"twist the {c} block to the right")
        out[f"rotate_{c}_block_left"] = (f"turn the {c} block counterclockwise", f"twist the {c} block to the left")
        out[f"push_{c}_block_right"] = (f"slide the {c} block to the right", f"nudge the {c} block rightwards")
        out[f"push_{c}_block_left"] = (f"slide the {c} block to the left", f"nudge the {c} block leftwards")
        out[f"lift_{c}_block_table"] = (f"pick the {c} block up from the table", f"raise the {c} block off the table")
        out[f"lift_{c}_block_slider"] = (f"take the {c} block out of the cabinet", f"grab the {c} block in the cabinet")
        out[f"lift_{c}_block_drawer"] = (f"take the {c} block out of the drawer", f"grab the {c} block in the drawer")
    return out


_SENTENCES: dict[str, tuple[str, ...]] = {
    **_block_tasks(),
    "move_slider_left": ("slide the cabinet door to the left", "move the sliding door leftwards"),
    "move_slider_right": ("slide the cabinet door to the right", "move the sliding door rightwards"),
    "open_drawer": ("pull the drawer open", "open the drawer"),
    "close_drawer": ("push the drawer shut", "close the drawer"),
    "place_in_slider": ("put the block you hold into the cabinet", "set the held block down in the cabinet"),
    "place_in_drawer": ("put the block you hold into the drawer", "set the held block down in the drawer"),
    "stack_block": ("put the held block on top of the other one", "stack the block you hold on another block"),
    "unstack_block": ("take the top block off the stack", "remove the block from the top of the stack"),
    "turn_on_lightbulb": ("switch the yellow lamp on", "push the switch up to light the lamp"),
    "turn_off_lightbulb": ("switch the yellow lamp off", "push the switch down to put the lamp out"),
    "turn_on_led": ("press the button to light the green light", "turn the green light on"),
    "turn_off_led": ("press the button to put the green light out", "turn the green light off"),
    "push_into_drawer": ("sweep the block on the table into the drawer", "push the table block into the drawer"),
}
assert set(_SENTENCES) == set(TASKS), sorted(set(TASKS) ^ set(_SENTENCES))

EVAL_INSTRUCTIONS: dict[str, str] = {t: _SENTENCES[t][0] for t in TASKS}
TRAIN_INSTRUCTIONS: dict[str, tuple[str, ...]] = {t: _SENTENCES[t] for t in TASKS}


def sample_instruction(task: str, rng: np.random.Generator) -> str:
    """One of the task's sentences, for a generated dataset's annotation."""
    if task not in TRAIN_INSTRUCTIONS:
        raise ValueError(f"unknown CALVIN task {task!r}")
    options = TRAIN_INSTRUCTIONS[task]
    return options[int(rng.integers(len(options)))]
