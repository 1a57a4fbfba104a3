"""The built-in CALVIN-style tabletop benchmark: scene, physics, rendering, oracle, experts, chains."""

from vampo.envs.tabletop.chains import (
    SymbolicState,
    eval_sequences,
    feasible_tasks,
    sample_chain,
    start_state_for_task,
    symbolic_state,
    with_held_block,
)
from vampo.envs.tabletop.env import TabletopEnv, TabletopVecEnv
from vampo.envs.tabletop.experts import TabletopExpert
from vampo.envs.tabletop.instructions import (
    EVAL_INSTRUCTIONS,
    TRAIN_INSTRUCTIONS,
    eval_instruction,
    instructions,
    sample_instruction,
)
from vampo.envs.tabletop.scene import SCENES, LayoutBatch, sample_start_state
from vampo.envs.tabletop.tasks import TASK_CATEGORIES, TASKS, TaskOracle, completion_matrix, tasks_completed

__all__ = [
    "EVAL_INSTRUCTIONS",
    "SCENES",
    "TASKS",
    "TASK_CATEGORIES",
    "TRAIN_INSTRUCTIONS",
    "LayoutBatch",
    "SymbolicState",
    "TabletopEnv",
    "TabletopExpert",
    "TabletopVecEnv",
    "TaskOracle",
    "completion_matrix",
    "eval_instruction",
    "eval_sequences",
    "feasible_tasks",
    "instructions",
    "sample_chain",
    "sample_instruction",
    "sample_start_state",
    "start_state_for_task",
    "symbolic_state",
    "tasks_completed",
    "with_held_block",
]
