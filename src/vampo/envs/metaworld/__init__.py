"""MetaWorld v3 (MuJoCo) behind the environment protocol: `MetaWorldVecEnv`, scripted experts, task sets.

Importing this package chooses MuJoCo's headless GL backend (MUJOCO_GL: the user's, else egl, else osmesa)
before anything imports `mujoco`. The names exported here need no MuJoCo; the env, renderer, experts and
rollout live in `vampo.envs.metaworld.{env,render,experts,rollout}`. See docs/metaworld.md.
"""

from vampo.envs.metaworld.gl import select_gl_backend

select_gl_backend()

from vampo.envs.metaworld.actions import POS_GAIN, absolute_actions, from_metaworld, to_metaworld  # noqa: E402
from vampo.envs.metaworld.tasks import (  # noqa: E402
    MT10,
    MT50,
    TASK_DESCRIPTIONS,
    TASK_SETS,
    instruction,
    resolve_tasks,
    task_index,
)

__all__ = [
    "MT10",
    "MT50",
    "POS_GAIN",
    "TASK_DESCRIPTIONS",
    "TASK_SETS",
    "absolute_actions",
    "from_metaworld",
    "instruction",
    "resolve_tasks",
    "select_gl_backend",
    "task_index",
    "to_metaworld",
]
