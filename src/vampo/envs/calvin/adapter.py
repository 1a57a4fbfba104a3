"""Real CALVIN (github.com/mees/calvin) behind our VecEnv protocol, for `vampo.envs.chains.run_chains`.

`CalvinVecEnv` steps N `calvin_env` PlayTableSimEnv instances in lockstep (worker processes stepped in parallel, or
PyBullet clients of this process) and maps their observations to our dict; `CalvinOracle` judges a subtask with
CALVIN's own task checker (`Tasks.get_task_info_for_set` on the `get_info()` dicts at the subtask's start and now),
so success is decided exactly as in `calvin_agent/evaluation/evaluate_policy.py`. `calvin_sequences` gives CALVIN's
evaluation chains. `make_calvin_env` builds the envs from calvin_env's own configs (scene A–D) or from a CALVIN
dataset's `validation/.hydra/merged_config.yaml`.

What comes from where: calvin_env (the simulator, its task checker `conf/tasks/new_playtable_tasks.yaml`) is needed
for anything that steps. calvin_agent (CALVIN's models package) is optional: when it is importable its
`get_sequences`, `get_env_state_for_initial_condition`, task config and validation instructions are used; without
it `vampo.envs.calvin.sequences` (our implementation of the same draw, verified chain for chain) and our own
instructions (`instructions.py`) stand in. Every import of calvin_env / calvin_agent / hydra / omegaconf happens
inside a function and, when missing, raises an ImportError that says what to install (docs/calvin.md).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from vampo.envs import protocol

log = logging.getLogger(__name__)

CALVIN_INSTALL_HELP = (
    "Real CALVIN needs CALVIN's simulator, calvin_env (PyBullet; not on the package registry):\n"
    "  pip install -e '.[calvin]'                      # in vampo's checkout: calvin_env's dependencies\n"
    "  pip install --no-deps -e PATH/TO/calvin_env      # a clone of github.com/mees/calvin_env (or put it on "
    "sys.path)\n"
    "Optional, for CALVIN's own sequence list and instructions: pip install -e calvin_models (calvin_agent, from "
    "github.com/mees/calvin). A CALVIN dataset (`cd dataset && sh download_data.sh D`, then dataset_path=.../task_D_D)"
    " is optional too: without one the env is built from calvin_env's scene configs (env.scene=A..D). "
    "See docs/calvin.md."
)
AGENT_TASKS_CONFIG = "callbacks/rollout/tasks/new_playtable_tasks.yaml"  # under calvin_models/conf
ENV_TASKS_CONFIG = "conf/tasks/new_playtable_tasks.yaml"  # under the calvin_env checkout (the same table)
ANNOTATIONS_CONFIG = "annotations/new_playtable_validation.yaml"  # the evaluation instructions, one list per task
CALVIN_CHAIN_LEN = 5  # get_sequences draws chains of 5 subtasks
CALVIN_NUM_CHAINS = 1000  # evaluate_policy.py's NUM_SEQUENCES
LONG_CHAIN_LEN = 10  # L-CALVIN


def _import(module: str) -> ModuleType:
    """Import one of CALVIN's modules, or fail with the install instructions."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"cannot import {module!r} ({e}).\n{CALVIN_INSTALL_HELP}") from e


def has_calvin_agent() -> bool:
    """Whether CALVIN's models package (calvin_agent: sequences, instructions) is importable."""
    try:
        importlib.import_module("calvin_agent.evaluation.multistep_sequences")
        return True
    except ImportError:
        return False
    except Exception as e:  # installed but broken (e.g. a missing dependency of its own): use ours, say why
        log.warning("calvin_agent is installed but cannot be imported (%s): using vampo's CALVIN sequences", e)
        return False


def calvin_conf_dir() -> Path:
    """`calvin_models/conf` of the installed calvin_agent (where evaluate_policy.py reads its configs)."""
    mod = _import("calvin_agent.evaluation.multistep_sequences")
    # calvin_models/calvin_agent/evaluation/multistep_sequences.py → calvin_models/conf
    conf = Path(mod.__file__).resolve().parents[2] / "conf"
    if not conf.is_dir():
        raise FileNotFoundError(f"calvin_models config folder not found: {conf} (is calvin_models installed with -e?)")
    return conf


def _load_yaml(path: str | Path, what: str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN {what} not found: {path}")
    return _import("omegaconf").OmegaConf.load(path)


def default_tasks_config() -> Path:
    """CALVIN's task table: calvin_models' copy when calvin_agent is installed, else calvin_env's (identical)."""
    if has_calvin_agent():
        path = calvin_conf_dir() / AGENT_TASKS_CONFIG
        if path.is_file():
            return path
    from vampo.envs.calvin.sim import calvin_env_root

    return calvin_env_root() / ENV_TASKS_CONFIG


def calvin_obs(obs: Mapping[str, Any]) -> dict[str, Any]:
    """One CALVIN observation (`rgb_obs`, `robot_obs`, `scene_obs`; `depth_obs`, `sim` if given) as our dict."""
    rgb = obs["rgb_obs"]
    out: dict[str, Any] = {
        "rgb_static": np.asarray(rgb["rgb_static"], dtype=np.uint8),  # (200, 200, 3)
        "rgb_gripper": np.asarray(rgb["rgb_gripper"], dtype=np.uint8),  # (84, 84, 3)
        "robot_obs": np.asarray(obs["robot_obs"], dtype=np.float64).reshape(protocol.ROBOT_OBS_DIM),
        "scene_obs": np.asarray(obs["scene_obs"], dtype=np.float64).reshape(protocol.SCENE_OBS_DIM),
    }
    for key, depth in (obs.get("depth_obs") or {}).items():
        out[key] = np.asarray(depth, dtype=np.float32)  # depth_static (200, 200), depth_gripper (84, 84)
    if "sim" in obs:
        out["sim"] = obs["sim"]
    return out


class CalvinOracle:
    """CALVIN's task checker (a `calvin_env.envs.tasks.Tasks`) over the `info` column of our batched states."""

    def __init__(self, tasks: Any):
        self.tasks = tasks  # anything with get_task_info(start, end) and get_task_info_for_set(start, end, filter)

    @classmethod
    def from_calvin(cls, tasks_config: str | Path | None = None) -> CalvinOracle:
        """`hydra.utils.instantiate` of CALVIN's new_playtable_tasks.yaml (or of `tasks_config`)."""
        cfg = _load_yaml(tasks_config if tasks_config is not None else default_tasks_config(), "task config")
        return cls(_import("hydra.utils").instantiate(cfg))

    def success(self, start: Mapping[str, Any], end: Mapping[str, Any], tasks: Sequence[str | None]) -> np.ndarray:
        """(N,) bool: env i completed tasks[i] between its `info` in `start` and in `end` (None: False)."""
        s_info, e_info = _info_column(start), _info_column(end)
        if len(tasks) != len(s_info) or len(tasks) != len(e_info):
            raise ValueError(f"{len(tasks)} tasks for {len(s_info)} start / {len(e_info)} end states")
        check = self.tasks.get_task_info_for_set
        done = [t is not None and t in check(s, e, {t}) for s, e, t in zip(s_info, e_info, tasks, strict=True)]
        return np.array(done, dtype=bool)

    def tasks_completed(self, start_state: Mapping[str, Any], end_state: Mapping[str, Any]) -> set[str]:
        """Every CALVIN task completed between two single-env states (the `Oracle` protocol)."""
        (s,), (e,) = _info_column(start_state), _info_column(end_state)
        return set(self.tasks.get_task_info(s, e))


def _info_column(state: Mapping[str, Any]) -> list[Any]:
    if "info" not in state:
        raise ValueError("CALVIN states need an 'info' entry (CalvinVecEnv.get_state() provides it)")
    info = state["info"]
    return [info] if isinstance(info, Mapping) else list(info)


class CalvinVecEnv:
    """N CALVIN envs stepped in lockstep: our observation dict, (N, 7) relative actions, states with `info`.

    `envs` are PlayTableSimEnv-like objects (`reset(robot_obs=, scene_obs=)`, `step(a) -> (obs, r, done, info)`,
    `get_info()`); those with `step_async`/`step_wait` (worker processes) are stepped in parallel. Success is judged
    by `self.oracle.success(start_state, self.get_state(), tasks)`. States carry `info` (each env's get_info(), the
    oracle's input) and, from our simulators, `sim` (the robot's IK target and the table's link poses: what the
    scripted experts plan with).
    """

    def __init__(self, envs: Sequence[Any], oracle: CalvinOracle):
        if not envs:
            raise ValueError("CalvinVecEnv needs at least one env")
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.oracle = oracle
        self._obs: list[dict[str, Any]] = [{} for _ in self.envs]
        self._info = np.empty(self.num_envs, dtype=object)  # (N,) each env's get_info() dict

    def subset(self, m: int) -> CalvinVecEnv:
        """A view on the first m envs (same simulator instances and oracle), e.g. for a last, smaller batch."""
        if not 1 <= m <= self.num_envs:
            raise ValueError(f"subset size must be in 1..{self.num_envs}, got {m}")
        return CalvinVecEnv(self.envs[:m], self.oracle)

    def render(self) -> np.ndarray:
        """Static camera images of the current observations, (N, 200, 200, 3) uint8."""
        return self._batch()["rgb_static"]

    @property
    def cameras_on(self) -> bool:
        """Whether observations carry camera images (off: zeros of the same shapes, for scripted controllers)."""
        return all(getattr(e, "cameras_on", True) for e in self.envs)

    @cameras_on.setter
    def cameras_on(self, value: bool) -> None:
        for e in self.envs:
            if hasattr(e, "cameras_on"):
                e.cameras_on = bool(value)

    def reset(
        self, seed: int | None = None, states: Mapping[str, np.ndarray] | None = None, **kwargs: Any
    ) -> dict[str, np.ndarray]:
        """Reset every env to the batched `states` (robot_obs (N, 15), scene_obs (N, 24)), or CALVIN's default."""
        if states is None:
            for i, env in enumerate(self.envs):
                self._record(i, env.reset(), env.get_info())
            return self._batch()
        return self.set_state(states)

    def set_state(self, state: Mapping[str, np.ndarray], indices: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """Reset some envs (all when `indices` is None) to robot_obs/scene_obs rows; `info` is re-read, not set."""
        idx = list(range(self.num_envs)) if indices is None else [int(i) for i in indices]
        robot = np.asarray(state["robot_obs"], dtype=np.float64).reshape(-1, protocol.ROBOT_OBS_DIM)
        scene = np.asarray(state["scene_obs"], dtype=np.float64).reshape(-1, protocol.SCENE_OBS_DIM)
        if robot.shape[0] != len(idx) or scene.shape[0] != len(idx):
            rows = f"{robot.shape[0]} robot_obs / {scene.shape[0]} scene_obs rows"
            raise ValueError(f"state has {rows}, expected {len(idx)}")
        if all(hasattr(self.envs[i], "reset_async") for i in idx):
            for row, i in enumerate(idx):
                self.envs[i].reset_async(robot[row].copy(), scene[row].copy())
            obs = [self.envs[i].reset_wait() for i in idx]
            for i, o in zip(idx, obs, strict=True):
                self._record(i, o, self.envs[i].get_info())
            return self._batch()
        for row, i in enumerate(idx):
            env = self.envs[i]
            self._record(i, env.reset(robot_obs=robot[row].copy(), scene_obs=scene[row].copy()), env.get_info())
        return self._batch()

    def step(self, actions: np.ndarray, moving: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Apply (N, 7) CALVIN `rel_actions` (clipped; gripper snapped to ±1) to each env — only to those in
        `moving` (N,) bool if given, the others keep their state; the new observations."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, protocol.ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, 7), got {actions.shape}")
        a = protocol.clip_action(actions).astype(np.float64)  # (N, 7); calvin's robot scales its row in place
        idx = range(self.num_envs) if moving is None else np.flatnonzero(protocol.moving_mask(moving, self.num_envs))
        envs = [(int(i), self.envs[i]) for i in idx]
        if all(hasattr(env, "step_async") for _, env in envs):
            for i, env in envs:
                env.step_async(a[i].copy())
            for i, env in envs:
                obs, _, _, info = env.step_wait()
                self._record(i, obs, info)
            return self._batch()
        for i, env in envs:
            obs, _, _, info = env.step(a[i].copy())
            self._record(i, obs, info)
        return self._batch()

    def get_state(self) -> dict[str, np.ndarray]:
        """Copies of the batched state: robot_obs (N, 15), scene_obs (N, 24) float64, info (N,) object [, sim]."""
        state = {
            "robot_obs": np.stack([o["robot_obs"] for o in self._obs]),
            "scene_obs": np.stack([o["scene_obs"] for o in self._obs]),
            "info": self._info.copy(),
        }
        if all("sim" in o for o in self._obs):
            sim = np.empty(self.num_envs, dtype=object)
            for i, o in enumerate(self._obs):
                sim[i] = o["sim"]
            state["sim"] = sim
        return state

    def depth(self) -> dict[str, np.ndarray]:
        """The depth maps of the current observations (our simulators built with depth=True), batched."""
        keys = [k for k in self._obs[0] if k.startswith("depth_")]
        return {k: np.stack([o[k] for o in self._obs]) for k in keys}

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _record(self, i: int, obs: Mapping[str, Any], info: Any) -> None:
        self._obs[i] = calvin_obs(obs)
        self._info[i] = info

    def _batch(self) -> dict[str, np.ndarray]:
        if any(not o for o in self._obs):
            raise RuntimeError("CalvinVecEnv: call reset() before stepping or reading observations")
        out = {k: np.stack([o[k] for o in self._obs]) for k in protocol.OBS_KEYS}  # (N, ...)
        out["robot_obs"] = out["robot_obs"].astype(np.float32)
        out["scene_obs"] = out["scene_obs"].astype(np.float32)
        return out


def make_calvin_env(
    dataset_path: str | Path | None = None,
    n: int = 1,
    split: str = "validation",
    tasks_config: str | Path | None = None,
    oracle: CalvinOracle | None = None,
    scene: str = "D",
    use_egl: bool = False,
    processes: bool | None = None,
    cameras_on: bool = True,
    depth: bool = False,
) -> CalvinVecEnv:
    """N CALVIN envs and CALVIN's task checker.

    With `dataset_path` (a CALVIN dataset root such as task_D_D) the env config is `<split>/.hydra/merged_config.yaml`
    as CALVIN's evaluation reads it (`get_env(dataset_path / "validation")`), cameras restricted to static and
    gripper; without it, calvin_env's own `config_data_collection` for `scene` (A–D). `processes` (default: n > 1)
    runs each env in its own worker process; `cameras_on=False` skips the cameras. The oracle is CALVIN's task checker
    (`tasks_config`, else calvin_models' or calvin_env's new_playtable_tasks.yaml) unless `oracle` is given.
    """
    from vampo.envs.calvin import sim

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    sim.import_calvin_env()  # first: without calvin_env the install instructions, not a missing-file error
    if dataset_path:
        cfg = sim.dataset_env_config(Path(dataset_path) / split, use_egl=use_egl)
    else:
        cfg = sim.env_config(scene, use_egl=use_egl)
    oracle = oracle if oracle is not None else CalvinOracle.from_calvin(tasks_config)
    processes = n > 1 if processes is None else processes
    return CalvinVecEnv(sim.make_sims(cfg, n, processes=processes, cameras_on=cameras_on, depth=depth), oracle)


def calvin_annotations(path: str | Path | None = None) -> tuple[dict[str, str], str]:
    """(task → the instruction it is evaluated with, where they come from).

    `path`: a YAML file mapping each task to a list of sentences (CALVIN's `new_playtable_validation.yaml` format;
    the first one is used, as CALVIN does). Without it: calvin_agent's validation sentences when installed, else
    vampo's own sentences (`instructions.EVAL_INSTRUCTIONS`: not CALVIN's wording).
    """
    if path is None and has_calvin_agent():
        path = calvin_conf_dir() / ANNOTATIONS_CONFIG
    if path is None:
        from vampo.envs.calvin.instructions import EVAL_INSTRUCTIONS

        return dict(EVAL_INSTRUCTIONS), "vampo"
    cfg = _load_yaml(path, "instruction file")
    out = {}
    for task, sentences in cfg.items():
        if isinstance(sentences, str) or not len(sentences):
            raise ValueError(f"{path}: task {task!r} needs a list of sentences, got {sentences!r}")
        out[str(task)] = str(sentences[0])
    return out, str(path)


def calvin_sequences(
    n: int = 1000, seed: int = 0, chain_len: int = CALVIN_CHAIN_LEN, scene: str = "D", num_workers: int | None = None
) -> list[tuple[str, dict[str, np.ndarray], tuple[str, ...]]]:
    """CALVIN's evaluation chains as our (scene, start state, chain) triples.

    chain_len <= 5: seed 0 gives the first n of CALVIN's own list of 1000, `get_sequences(1000)` (fixed inside it;
    n > 1000: `get_sequences(n)`); another seed draws n of the 1000 at random (quick, independent subsets);
    chain_len < 5 keeps each chain's prefix.
    chain_len 6..10: L-CALVIN-style chains of our own sampler (`sequences.long_chains`, seeded by `seed`).
    Each symbolic start state becomes robot_obs / scene_obs by CALVIN's `get_env_state_for_initial_condition`.
    calvin_agent's functions are used when it is installed, `vampo.envs.calvin.sequences` otherwise.
    CALVIN's start states are scene D's; for scene A–C the blocks are moved onto that scene's surfaces
    (`sim.for_scene`; needs calvin_env's scene configs).
    """
    if not 1 <= chain_len <= LONG_CHAIN_LEN:
        raise ValueError(f"chain_len must be in 1..{LONG_CHAIN_LEN} (5: CALVIN, 10: L-CALVIN), got {chain_len}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    pairs, to_state = _chain_source(n, seed, chain_len, num_workers)
    out = []
    for initial_condition, chain in pairs:
        robot_obs, scene_obs = to_state(initial_condition)
        if scene != "D":
            from vampo.envs.calvin.sim import for_scene

            scene_obs = for_scene(scene_obs, scene)
        state = {"robot_obs": np.asarray(robot_obs, np.float64), "scene_obs": np.asarray(scene_obs, np.float64)}
        out.append((scene, state, tuple(str(t) for t in chain)[:chain_len]))
    return out


def sequence_source() -> str:
    """Which implementation `calvin_sequences` uses: "calvin_agent" or "vampo"."""
    return "calvin_agent" if has_calvin_agent() else "vampo"


def _chain_source(n: int, seed: int, chain_len: int, num_workers: int | None) -> tuple[list[Any], Any]:
    from vampo.envs.calvin import sequences as ours

    agent = has_calvin_agent()
    if agent:
        get_sequences = _import("calvin_agent.evaluation.multistep_sequences").get_sequences
        to_state = _import("calvin_agent.evaluation.utils").get_env_state_for_initial_condition
    else:
        to_state = ours.initial_state

        def get_sequences(k: int, num_workers: int | None = None) -> list[Any]:
            return ours.calvin_chains(k)

    if chain_len > CALVIN_CHAIN_LEN:
        return ours.long_chains(n, chain_len, seed=seed), to_state
    pool = list(get_sequences(max(n, CALVIN_NUM_CHAINS), num_workers=num_workers))
    if seed == 0:  # a prefix of CALVIN's list, so that n chains are the first n of a full evaluation's
        return pool[:n], to_state
    pick = np.random.default_rng(seed).choice(len(pool), size=min(n, len(pool)), replace=False)
    return [pool[i] for i in pick], to_state
