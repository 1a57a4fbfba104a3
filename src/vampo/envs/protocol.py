"""The environment protocol shared by every benchmark (docs/interfaces.md), and the plug-in registry.

Observation (one env): `rgb_static` uint8 (H, W, 3), `rgb_gripper` uint8 (h, w, 3), `robot_obs` float32 (15,),
`scene_obs` float32 (24,); vectorised envs return the same keys with a leading env dim N.
Action: float32 (7,) CALVIN relative action in [-1, 1]: Δposition · 50, Δeuler · 20, gripper ±1 (−1 close).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np

ACTION_DIM = 7
ROBOT_OBS_DIM = 15
SCENE_OBS_DIM = 24
POS_SCALE = 50.0  # rel action = Δposition (m) · 50, clipped to [-1, 1]
ORN_SCALE = 20.0  # rel action = Δeuler (rad) · 20, clipped to [-1, 1]
GRIPPER_OPEN, GRIPPER_CLOSE = 1.0, -1.0
OBS_KEYS = ("rgb_static", "rgb_gripper", "robot_obs", "scene_obs")


class Observation(TypedDict):
    rgb_static: np.ndarray  # uint8 (H, W, 3) or (N, H, W, 3)
    rgb_gripper: np.ndarray  # uint8 (h, w, 3) or (N, h, w, 3)
    robot_obs: np.ndarray  # float32 (15,) or (N, 15)
    scene_obs: np.ndarray  # float32 (24,) or (N, 24)


def clip_action(action: np.ndarray) -> np.ndarray:
    """CALVIN's clipping: motion to [-1, 1], gripper to ±1 (> 0 opens)."""
    a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
    a[..., 6] = np.where(a[..., 6] > 0, GRIPPER_OPEN, GRIPPER_CLOSE)
    return a


def moving_mask(moving: np.ndarray, n: int) -> np.ndarray:
    """A vec env's `step(actions, moving)` mask as (n,) bool: the envs that step (the others keep their state)."""
    m = np.asarray(moving)
    if m.shape != (n,) or m.dtype != bool:
        raise ValueError(f"moving must be a bool mask of shape ({n},), got {m.dtype} {m.shape}")
    return m


def rel_action(delta_pos: np.ndarray, delta_euler: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """The relative action for a desired Δpos (m), Δeuler (rad) and gripper command (…, 7)."""
    a = np.concatenate(
        [np.asarray(delta_pos) * POS_SCALE, np.asarray(delta_euler) * ORN_SCALE, np.asarray(gripper)[..., None]], -1
    )
    return clip_action(a)


@runtime_checkable
class Oracle(Protocol):
    def tasks_completed(
        self, start_state: Mapping[str, np.ndarray], end_state: Mapping[str, np.ndarray]
    ) -> set[str]: ...


@runtime_checkable
class VecEnv(Protocol):
    """N envs stepped in one call; no auto-reset (the caller decides when a chain or subtask ends)."""

    num_envs: int

    def reset(self, seed: int | None = None, **kwargs: Any) -> Observation: ...

    def step(self, actions: np.ndarray) -> Observation: ...

    def get_state(self) -> dict[str, np.ndarray]: ...

    def set_state(self, state: Mapping[str, np.ndarray], indices: Sequence[int] | None = None) -> Observation: ...


# ------------------------------------------------------------------------------------- controllers


class Controller(Protocol):
    """What an episode or chain loop drives. `mask` marks the envs concerned; other rows are ignored."""

    def begin(self, state: Mapping[str, np.ndarray], tasks: Sequence[str | None], mask: np.ndarray) -> None:
        """A new (sub)task `tasks[i]` starts now for every env i in `mask`."""

    def act(self, obs: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
        """Action chunks (N, K, 7) for the envs in `mask` (rows outside it may be anything)."""


class RandomController:
    """Uniform random relative actions (K = 1): every benchmark's lower reference."""

    def __init__(self, n: int, seed: int = 0):
        self.n = n
        self.rng = np.random.default_rng(seed)

    def begin(self, state: Any, tasks: Any, mask: Any) -> None:
        pass

    def act(self, obs: Any, state: Any, mask: Any) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=(self.n, 1, ACTION_DIM)).astype(np.float32)


class ChunkQueue:
    """Per-env action chunks (N, K, 7): the controller is asked only for the envs whose chunk has run out."""

    def __init__(self, n: int):
        self.n = n
        self.chunks: np.ndarray | None = None  # (N, K, 7)
        self.ptr = np.zeros(n, int)  # next action of each env's chunk

    def spent(self) -> np.ndarray:
        """(N,) bool: the envs whose chunk has run out (or was dropped); all of them before the first refill."""
        return self.ptr >= (self.chunks.shape[1] if self.chunks is not None else 0)

    def refill(self, controller: Controller, obs: Any, state: Any, active: np.ndarray) -> None:
        """One batched `controller.act` for the active envs whose chunk is spent (or dropped)."""
        need = active & self.spent()
        if not need.any():
            return
        chunk = np.asarray(controller.act(obs, state, need), dtype=np.float32)
        if chunk.ndim != 3 or chunk.shape[0] != self.n or chunk.shape[2] != ACTION_DIM:
            raise ValueError(f"controller returned actions of shape {chunk.shape}, expected ({self.n}, K, 7)")
        if self.chunks is None or self.chunks.shape[1] != chunk.shape[1]:
            self.chunks = np.zeros_like(chunk)
        self.chunks[need] = chunk[need]
        self.ptr[need] = 0

    def pop(self) -> np.ndarray:
        """This step's action of every env (N, 7); an env past its chunk repeats the last action."""
        a = self.chunks[np.arange(self.n), np.minimum(self.ptr, self.chunks.shape[1] - 1)]
        self.ptr += 1
        return a

    def drop(self, mask: np.ndarray) -> None:
        """Discard the rest of these envs' chunks (re-plan on the next refill)."""
        if self.chunks is not None:
            self.ptr[mask] = self.chunks.shape[1]


# ------------------------------------------------------------------------------------- plug-ins

# A learned policy as the env sees it: `factory(n, instruction, first=0)` → a Controller for n envs that tells the
# policy `instruction(task)` for each (sub)task (the pipeline builds it; envs never import the models). `first`, the
# index of the batch's first chain or episode, seeds each env's own noise, so results do not depend on the batching.
PolicyFactory = Callable[..., Controller]


@dataclass
class EvalSettings:
    """An environment's evaluation settings; `name` picks the environment and with it the class of the rest."""

    name: str = "tabletop"

    @classmethod
    def choose(cls, name: str) -> type[EvalSettings]:
        return get_env(name).eval_settings


@dataclass
class GenerateSettings:
    """An environment's data-generation settings (expert demonstrations in CALVIN's layout); `name` as above."""

    name: str = "tabletop"

    @classmethod
    def choose(cls, name: str) -> type[GenerateSettings]:
        settings = get_env(name).generate_settings
        if settings is None:
            raise ValueError(f"environment {name!r} does not generate data (no scripted experts are wired in)")
        return settings


@dataclass
class EvalOutcome:
    """What an environment's evaluation loop returns; `metric` says how its headline is scored."""

    metric: str  # "chains" (CALVIN's protocol: success in a row, Avg Len) or "episodes" (success rate per task)
    summary: dict[str, Any]  # chains: success_in_a_row, avg_len, avg_len_ci95, num_chains, chain_len;
    #                          episodes: mean_success, num_tasks, episodes_per_task
    per_task: dict[str, dict[str, Any]]  # task → attempts, successes, success_rate (…)
    units: list[dict[str, Any]]  # one row per chain or per episode (what paired comparisons use)
    videos: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (file stem, (T, H, W, 3) uint8)
    fps: int = 15


class Environment(Protocol):
    """What an environment plug-in brings: settings, experts, its episode or chain loop and success metric."""

    name: str
    eval_settings: type[EvalSettings]
    generate_settings: type[GenerateSettings] | None

    def evaluate(self, settings: Any, policy: str | PolicyFactory, seed: int, record: int,
                 progress: bool) -> EvalOutcome:  # fmt: skip
        """Run the evaluation with "expert", "random" or a learned policy's factory; `seed` seeds the controller."""

    def generate(self, out: Path, settings: Any, encoder: Any, progress: bool, overwrite: bool,
                 resume: bool) -> dict[str, Any]:  # fmt: skip
        """Record expert demonstrations into out/settings.split (CALVIN's layout); returns the split's check."""

    def start_observations(self, settings: Any, n: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """The first observations (camera → (n, H, W, 3), robot_obs (n, 15)) of n evaluation episodes, and the
        instruction each starts with: the states the coupling analysis takes ∂a/∂v at."""


# name → module that defines `ENV`; imported on first use (MetaWorld needs MuJoCo, CALVIN its own packages).
# Adding an environment is one folder under vampo/envs/ and one line here.
REGISTRY: dict[str, str] = {
    "tabletop": "vampo.envs.tabletop.environment",
    "metaworld": "vampo.envs.metaworld.environment",
    "calvin": "vampo.envs.calvin.environment",
}


def env_names() -> list[str]:
    return list(REGISTRY)


def get_env(name: str) -> Environment:
    """The environment plug-in called `name`; the error lists the known ones."""
    if name not in REGISTRY:
        raise ValueError(f"unknown environment {name!r}; known: {env_names()}")
    return importlib.import_module(REGISTRY[name]).ENV
