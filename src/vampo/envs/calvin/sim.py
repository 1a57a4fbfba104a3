"""calvin_env's PlayTableSimEnv built headless from calvin_env's own configs, in this process or in a worker.

`env_config(scene=...)` composes calvin_env's `conf/config_data_collection.yaml` with hydra (`cameras=
static_and_gripper`, `scene=calvin_scene_<X>`, `env.use_egl`), the way calvin_env's own scripts compose it;
`dataset_env_config(folder)` loads a CALVIN dataset split's `.hydra/merged_config.yaml` instead, as CALVIN's
evaluation (`get_env`) does, keeping only the static and gripper cameras. `LocalSim` wraps one env; `WorkerSim`
runs one in its own process (its own PyBullet server), so N envs step in parallel and each one is the only
PyBullet client of its process: several clients in one process get parts of calvin_env's scene built in client 0
(the robot's base cylinder is created without a client id), which worker processes avoid.

What is fixed on our side for the current stack (calvin_env itself is left as it is): calvin_env logs the git
commit of its checkout and fails when it is not a git repository (a plain copy) — the lookup is made optional;
hydra's colorlog plugin is not needed (plain logging is composed); a closed env is marked so that neither
PlayTableSimEnv.__del__ nor pybullet's client wrapper disconnect a client id that PyBullet has given out again;
gym 0.26's numpy-2 notice is silenced. Rendering is the cost of a step (≈ 60 ms for both cameras with the CPU
TinyRenderer, the physics ≈ 2 ms; docs/calvin.md): `cameras_on=False` skips the cameras when nobody looks (scripted
experts, random actions).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
import multiprocessing as mp
import os
import sys
import traceback
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

SCENES = ("A", "B", "C", "D")
CAMERAS = ("static", "gripper")  # calvin_env camera names: rgb_static 200×200, rgb_gripper 84×84
BLOCK_NAMES = {"block_red": "red_block", "block_blue": "blue_block", "block_pink": "pink_block"}  # calvin → CALVIN eval
TABLE_LINKS = ("button_link", "switch_link", "slide_link", "drawer_link", "led_link", "light_link", "plank_link")
CALVIN_ENV_HELP = (
    "calvin_env (CALVIN's PyBullet simulator, github.com/mees/calvin_env) is needed: vampo's `calvin` extra brings its "
    "dependencies, calvin_env itself comes from a checkout or copy:\n"
    "  pip install -e '.[calvin]'                      # in vampo's checkout\n"
    "  echo PATH/TO/calvin_env > SITE_PACKAGES/calvin_env.pth   # or: pip install --no-deps -e PATH/TO/calvin_env\n"
    "(docs/calvin.md; ./run test-calvin does this with ../shared/calvin_env)."
)


def import_calvin_env() -> Any:
    """calvin_env.envs.play_table_env, with our compatibility fixes applied; an ImportError says what to install."""
    try:
        with _quiet():
            pte = importlib.import_module("calvin_env.envs.play_table_env")
    except ImportError as e:
        raise ImportError(f"cannot import calvin_env ({e}).\n{CALVIN_ENV_HELP}") from e
    if not getattr(pte, "_vampo_patched", False):
        lookup = pte.get_git_commit_hash

        def commit_or_unknown(path: Path) -> str:
            try:
                return lookup(path)
            except Exception:  # a copy without .git (or no git): calvin_env only logs the commit
                return "unknown (not a git checkout)"

        pte.get_git_commit_hash = commit_or_unknown
        pte._vampo_patched = True
    return pte


@contextlib.contextmanager
def _quiet():
    """Silence gym 0.26's numpy-2 notice (printed to stderr on import) and hydra's version_base warning."""
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        yield


def calvin_env_root() -> Path:
    """The calvin_env checkout (holding conf/ and data/) the importable calvin_env package comes from."""
    import_calvin_env()
    import calvin_env

    root = Path(calvin_env.__file__).resolve().parents[1]
    if not (root / "conf" / "config_data_collection.yaml").is_file():
        raise FileNotFoundError(f"calvin_env's configs not found under {root}/conf (calvin_env must be installed "
                                "from its checkout, e.g. pip install --no-deps -e PATH/TO/calvin_env)")  # fmt: skip
    return root


def env_config(scene: str = "D", use_egl: bool = False, overrides: Sequence[str] = ()) -> Any:
    """calvin_env's env config for scene A–D: `config_data_collection` with the static and gripper cameras."""
    return scene_config(scene, use_egl, overrides).env


def scene_config(scene: str = "D", use_egl: bool = False, overrides: Sequence[str] = ()) -> Any:
    """The whole composed `config_data_collection` (env, cameras, scene, robot) of `env_config`."""
    if scene not in SCENES:
        raise ValueError(f"CALVIN scene must be one of {list(SCENES)}, got {scene!r}")
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    conf = calvin_env_root() / "conf"
    args = [
        "cameras=static_and_gripper",
        f"scene=calvin_scene_{scene}",
        f"env.use_egl={str(bool(use_egl)).lower()}",
        "use_vr=false",
        "hydra/job_logging=default",  # calvin_env asks for hydra-colorlog, which is only cosmetic
        "hydra/hydra_logging=default",
        *overrides,
    ]
    hydra_was_on = GlobalHydra.instance().is_initialized()
    if hydra_was_on:  # someone else's hydra (e.g. calvin_agent's evaluation): keep it, compose in a fresh one
        saved = GlobalHydra.instance().hydra
        GlobalHydra.instance().clear()
    try:
        with _quiet(), initialize_config_dir(config_dir=str(conf), version_base=None):
            return compose("config_data_collection", overrides=args)
    finally:
        if hydra_was_on:
            GlobalHydra.instance().initialize(saved)


def scene_layout(scene: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """calvin_env's scene A–D: its `surfaces` (name → [[x, y, z] low, [x, y, z] high]) and the order of its blocks
    in scene_obs ("red_block", … as CALVIN's evaluation names them)."""
    from omegaconf import OmegaConf

    if scene not in SCENES:
        raise ValueError(f"CALVIN scene must be one of {list(SCENES)}, got {scene!r}")
    path = calvin_env_root() / "conf" / "scene" / f"calvin_scene_{scene}.yaml"
    cfg = OmegaConf.load(path)
    if "surfaces" not in cfg or "movable_objects" not in cfg.get("objects", {}):
        raise ValueError(f"{path}: no 'surfaces' or 'objects.movable_objects' section")
    surfaces = {k: np.asarray(v, dtype=np.float64) for k, v in OmegaConf.to_container(cfg.surfaces).items()}
    return surfaces, [BLOCK_NAMES.get(k, k) for k in cfg.objects.movable_objects]


def for_scene(scene_obs: np.ndarray, scene: str) -> np.ndarray:
    """A CALVIN start state (scene D's frame and block order) placed in scene A–D (`sequences.place_in_scene`)."""
    from vampo.envs.calvin.sequences import place_in_scene

    if scene == "D":
        return np.asarray(scene_obs, dtype=np.float64)
    surfaces, order = scene_layout(scene)
    return place_in_scene(scene_obs, surfaces, order)


def dataset_env_config(folder: str | Path, use_egl: bool | None = None) -> Any:
    """The env config of a CALVIN dataset split (`<folder>/.hydra/merged_config.yaml`), static + gripper cameras."""
    from omegaconf import OmegaConf

    path = Path(folder) / ".hydra" / "merged_config.yaml"
    if not path.is_file():
        raise FileNotFoundError(
            f"CALVIN env config not found: {path} (dataset_path must be a CALVIN dataset root such as task_D_D, "
            "holding training/ and validation/; see `sh download_data.sh D` in CALVIN's dataset/ folder)"
        )
    cfg = OmegaConf.load(path)
    if "env" not in cfg:
        raise ValueError(f"{path}: no 'env' section (not a CALVIN dataset's merged config)")
    for cam in [c for c in cfg.cameras if c not in CAMERAS]:  # e.g. tactile: needs tacto, not observed by policies
        del cfg.cameras[cam]
    if use_egl is not None:
        cfg.env.use_egl = bool(use_egl)
    return cfg.env


def build_sim(cfg: Any) -> Any:
    """A PlayTableSimEnv from an env config, headless, with scene info (what CALVIN's task checker reads)."""
    import hydra

    import_calvin_env()
    with _quiet():
        return hydra.utils.instantiate(cfg, show_gui=False, use_vr=False, use_scene_info=True)


def close_sim(env: Any) -> None:
    """Disconnect once, then mark the env (and pybullet's client wrapper) closed so nothing disconnects again."""
    if getattr(env, "cid", -1) < 0:
        return
    with contextlib.redirect_stdout(io.StringIO()):  # calvin_env prints "disconnecting id N from server"
        try:
            env.close()
        except Exception as e:  # pragma: no cover - a server already gone
            log.debug("closing calvin env: %s", e)
    env.cid = -1
    env.close = lambda: None  # PlayTableSimEnv.__del__ would close (and print) again
    client = getattr(env, "p", None)
    if client is not None and hasattr(client, "_client"):
        client._client = -1


class LocalSim:
    """One PlayTableSimEnv in this process, with the calls CalvinVecEnv and the experts need.

    `reset`/`step`/`get_info`/`get_obs`/`render` are PlayTableSimEnv's; `cameras_on=False` skips the cameras
    (images are zeros; the physics is the same); every observation also carries `sim`: the robot's internal IK
    target (calvin_env integrates relative actions into it) and the table's link poses — what the scripted experts
    plan with.
    """

    def __init__(self, cfg: Any, cameras_on: bool = True, depth: bool = False):
        self.env = build_sim(cfg)
        self.cameras_on = cameras_on
        self.depth = depth
        self.table = next(o for o in self.env.scene.fixed_objects if o.name == "table")
        names = {}
        p, cid = self.env.p, self.env.cid
        for j in range(p.getNumJoints(self.table.uid, physicsClientId=cid)):
            names[p.getJointInfo(self.table.uid, j, physicsClientId=cid)[12].decode()] = j
        self._links = {k: names[k] for k in TABLE_LINKS if k in names}
        self._shapes = {name: cam for name in CAMERAS for cam in self.env.cameras if cam.name == name}
        self._geometry: dict[str, Any] | None = None
        # where each block's pose sits in scene_obs: the scene config's order of its movable objects
        self._slots = {BLOCK_NAMES.get(o.name, o.name): 6 + 6 * i for i, o in enumerate(self.env.scene.movable_objects)}

    # PlayTableSimEnv's interface ---------------------------------------------------------------------
    def reset(self, robot_obs: np.ndarray | None = None, scene_obs: np.ndarray | None = None) -> dict[str, Any]:
        if robot_obs is None and scene_obs is None:
            self.env.reset()
        else:
            self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        return self.get_obs()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        env = self.env
        if self.cameras_on:  # calvin_env's own step (it renders); our extras are added to its observation
            obs, reward, done, info = env.step(np.array(action, dtype=np.float64))
            return self._extend(obs), reward, done, info
        env.robot.apply_action(np.array(action, dtype=np.float64))  # PlayTableSimEnv.step without the cameras
        for _ in range(env.action_repeat):
            env.p.stepSimulation(physicsClientId=env.cid)
        env.scene.step()
        return self.get_obs(), 0, False, env.get_info()

    def get_obs(self) -> dict[str, Any]:
        env = self.env
        if self.cameras_on:
            return self._extend(env.get_obs())
        obs: dict[str, Any] = dict(env.get_state_obs())
        obs["rgb_obs"] = {f"rgb_{n}": np.zeros((c.height, c.width, 3), np.uint8) for n, c in self._shapes.items()}
        obs["depth_obs"] = {f"depth_{n}": np.zeros((c.height, c.width), np.float32) for n, c in self._shapes.items()}
        return self._extend(obs)

    def _extend(self, obs: dict[str, Any]) -> dict[str, Any]:
        if not self.depth:
            obs["depth_obs"] = {}
        obs["sim"] = self.sim_state()
        return obs

    def render(self) -> np.ndarray:
        """The static camera's image now, (200, 200, 3) uint8 (PlayTableSimEnv.render("rgb_array"))."""
        return self.env.render(mode="rgb_array")

    def get_info(self) -> dict[str, Any]:
        return self.env.get_info()

    def close(self) -> None:
        close_sim(self.env)

    # what the experts read -----------------------------------------------------------------------------
    def geometry(self) -> dict[str, Any]:
        """Where the handles are relative to their links (world axes), found by casting rays at the table.

        Measured once, with every joint of the table at 0 (the links move rigidly with their joints, so the
        offsets hold in every state); the experts add them to the live link positions.
        """
        if self._geometry is None:
            self._geometry = _table_geometry(self.env, self.table.uid, self._links, dict(self.env.scene.surfaces))
        return self._geometry

    def sim_state(self) -> dict[str, Any]:
        env = self.env
        p, cid = env.p, env.cid
        links = {}
        for name, j in self._links.items():
            ls = p.getLinkState(self.table.uid, j, physicsClientId=cid)
            aabb = p.getAABB(self.table.uid, j, physicsClientId=cid)
            links[name] = {"pos": np.array(ls[0]), "aabb": (np.array(aabb[0]), np.array(aabb[1]))}
        blocks = {}
        for obj in env.scene.movable_objects:
            aabb = p.getAABB(obj.uid, physicsClientId=cid)
            blocks[obj.name] = {"aabb": (np.array(aabb[0]), np.array(aabb[1]))}
        return {
            "target_pos": np.array(env.robot.target_pos, dtype=np.float64),
            "target_orn": np.array(env.robot.target_orn, dtype=np.float64),
            "links": links,
            "blocks": blocks,
            "slots": self._slots,
        }


def _table_geometry(env: Any, uid: int, links: Mapping[str, int], surfaces: Mapping[str, Any]) -> dict[str, Any]:
    p, cid = env.p, env.cid
    saved = {j: p.getJointState(uid, j, physicsClientId=cid)[0] for j in links.values()}
    for j in links.values():
        p.resetJointState(uid, j, 0.0, physicsClientId=cid)
    pos = {k: np.array(p.getLinkState(uid, j, physicsClientId=cid)[0]) for k, j in links.items()}

    def down(x: float, ys: np.ndarray, z_hi: float, z_lo: float, link: str) -> list[tuple[float, float]]:
        rays = p.rayTestBatch([[x, y, z_hi] for y in ys], [[x, y, z_lo] for y in ys], physicsClientId=cid)
        return [(float(y), r[3][2]) for y, r in zip(ys, rays, strict=True) if r[0] == uid and r[1] == links[link]]

    try:
        geo: dict[str, Any] = {}
        # drawer: its handle bar is the front-most run of hits on the drawer link seen from above
        d = pos["drawer_link"]
        hits = down(d[0], np.arange(d[1] - 0.30, d[1] - 0.02, 0.004), d[2] + 0.12, d[2] - 0.12, "drawer_link")
        if not hits:
            raise RuntimeError("drawer handle not found")
        bar = [hits[0]]
        for y, z in hits[1:]:
            if y - bar[-1][0] > 0.0045:
                break
            bar.append((y, z))
        bar_front, bar_back, bar_top = bar[0][0], bar[-1][0], max(z for _, z in bar)
        geo["drawer_front"] = np.array([0.0, bar_front - d[1], bar_top - 0.02 - d[2]])
        geo["drawer_hook"] = np.array([0.0, bar_back + 0.021 - d[1], bar_top - 0.02 - d[2]])
        lo, hi = p.getJointInfo(uid, links["drawer_link"], physicsClientId=cid)[8:10]
        geo["drawer_pull"] = float(hi - lo)
        geo["drawer_inside"] = np.array([0.0, -0.04, 0.07])
        # sliding door: the narrow bar (≤ 7 cm along x) hit from both sides by horizontal rays
        s = pos["slide_link"]
        best = None
        for dz in (0.027, 0.0, 0.05, 0.08):
            z = s[2] + dz
            for y in np.arange(s[1] - 0.12, s[1] + 0.02, 0.004):
                a = p.rayTest([s[0] - 0.5, y, z], [s[0] + 0.8, y, z], physicsClientId=cid)[0]
                b = p.rayTest([s[0] + 0.8, y, z], [s[0] - 0.5, y, z], physicsClientId=cid)[0]
                if a[0] == uid and a[1] == links["slide_link"] and b[0] == uid and b[1] == links["slide_link"]:
                    width = b[3][0] - a[3][0]
                    if 0.01 < width < 0.07:
                        best = best or []
                        best.append((y, (a[3][0] + b[3][0]) / 2, z))
            if best:
                break
        if not best:
            raise RuntimeError("sliding door handle not found")
        ys = [b[0] for b in best]
        geo["slide_handle"] = np.array([float(np.median([b[1] for b in best])) - s[0], (min(ys) + max(ys)) / 2 - s[1],
                                        best[0][2] - s[2]])  # fmt: skip
        # switch: a lever on a rail; its top seen from above, its rail from the joint axis
        w = pos["switch_link"]
        top = down(w[0], np.arange(w[1] - 0.08, w[1] + 0.06, 0.004), w[2] + 0.2, w[2] - 0.1, "switch_link")
        if not top:
            raise RuntimeError("switch not found")
        front_y, top_z = top[0][0], max(z for _, z in top)
        geo["switch_front"] = np.array([0.0, front_y - 0.022 - w[1], top_z - 0.012 - w[2]])
        geo["switch_top"] = np.array([0.0, float(np.mean([y for y, _ in top])) - w[1], top_z - w[2]])
        lo, hi = p.getJointInfo(uid, links["switch_link"], physicsClientId=cid)[8:10]
        p.resetJointState(uid, links["switch_link"], hi, physicsClientId=cid)
        moved = np.array(p.getLinkState(uid, links["switch_link"], physicsClientId=cid)[0]) - w
        geo["switch_axis"] = moved / np.linalg.norm(moved)
        b = pos["button_link"]
        r = p.rayTest([b[0], b[1], b[2] + 0.2], [b[0], b[1], b[2] - 0.1], physicsClientId=cid)[0]
        geo["button_top"] = float(r[3][2] - b[2]) if r[0] == uid else 0.013
        # the scene's surfaces (table, the cabinet's two compartments): [[x, y, z] low, [x, y, z] high] each
        geo["surfaces"] = {k: np.asarray(v, dtype=np.float64) for k, v in surfaces.items()}
        return geo
    finally:
        for j, v in saved.items():
            p.resetJointState(uid, j, v, physicsClientId=cid)


# ------------------------------------------------------------------------------------------------ workers


def _worker(conn: Any, cfg_yaml: str, cameras_on: bool, depth: bool) -> None:
    from omegaconf import OmegaConf

    try:
        sim = LocalSim(OmegaConf.create(cfg_yaml), cameras_on=cameras_on, depth=depth)
        conn.send(("ok", None))
    except BaseException as e:  # report the failure to the parent instead of dying silently
        conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        return
    try:
        while True:
            cmd, args = conn.recv()
            if cmd == "close":
                sim.close()
                conn.send(("ok", None))
                return
            try:
                if cmd == "set":
                    setattr(sim, args[0], args[1])
                    out = None
                else:
                    out = getattr(sim, cmd)(*args)
                conn.send(("ok", out))
            except Exception as e:
                conn.send(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    except (EOFError, KeyboardInterrupt):
        sim.close()


def start_method() -> str:
    """How worker processes start: $VAMPO_CALVIN_START_METHOD, else fork on Linux (no `__main__` guard needed in
    the caller's script; the worker touches only PyBullet), spawn elsewhere."""
    method = os.environ.get("VAMPO_CALVIN_START_METHOD") or ("fork" if sys.platform.startswith("linux") else "spawn")
    if method not in mp.get_all_start_methods():
        raise ValueError(f"VAMPO_CALVIN_START_METHOD={method!r}: not one of {mp.get_all_start_methods()}")
    return method


class WorkerSim:
    """A LocalSim in its own process, behind the same calls; `step_async`/`step_wait` overlap N envs."""

    def __init__(self, cfg: Any, cameras_on: bool = True, depth: bool = False):
        from omegaconf import OmegaConf

        ctx = mp.get_context(start_method())
        self.conn, child = ctx.Pipe()
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        yaml = OmegaConf.to_yaml(cfg, resolve=True)
        with _env_vars(env):
            self.proc = ctx.Process(target=_worker, args=(child, yaml, cameras_on, depth), daemon=True)
            self.proc.start()
        child.close()
        self._cameras_on = cameras_on
        self._wait()

    def _wait(self) -> Any:
        try:
            status, out = self.conn.recv()
        except EOFError as e:
            raise RuntimeError(f"calvin_env worker process {self.proc.pid} died (exit code {self.proc.exitcode})") \
                from e  # fmt: skip
        if status != "ok":
            raise RuntimeError(f"calvin_env worker process {self.proc.pid} failed: {out}")
        return out

    def _call(self, cmd: str, *args: Any) -> Any:
        self.conn.send((cmd, args))
        return self._wait()

    @property
    def cameras_on(self) -> bool:
        return self._cameras_on

    @cameras_on.setter
    def cameras_on(self, value: bool) -> None:
        self._call("set", "cameras_on", bool(value))
        self._cameras_on = bool(value)

    def render(self) -> np.ndarray:
        return self._call("render")

    def reset(self, robot_obs: np.ndarray | None = None, scene_obs: np.ndarray | None = None) -> dict[str, Any]:
        return self._call("reset", robot_obs, scene_obs)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        self.step_async(action)
        return self.step_wait()

    def step_async(self, action: np.ndarray) -> None:
        self.conn.send(("step", (np.asarray(action, dtype=np.float64),)))

    def step_wait(self) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        return self._wait()

    def reset_async(self, robot_obs: np.ndarray | None, scene_obs: np.ndarray | None) -> None:
        self.conn.send(("reset", (robot_obs, scene_obs)))

    def reset_wait(self) -> dict[str, Any]:
        return self._wait()

    def get_obs(self) -> dict[str, Any]:
        return self._call("get_obs")

    def get_info(self) -> dict[str, Any]:
        return self._call("get_info")

    def sim_state(self) -> dict[str, Any]:
        return self._call("sim_state")

    def geometry(self) -> dict[str, Any]:
        return self._call("geometry")

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self._call("close")
            except (RuntimeError, OSError, BrokenPipeError):
                pass
            self.proc.join(timeout=10)
            if self.proc.is_alive():
                self.proc.terminate()
        self.conn.close()


@contextlib.contextmanager
def _env_vars(values: Mapping[str, str]):
    old = dict(os.environ)
    os.environ.update(values)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(old)


def make_sims(cfg: Any, n: int, processes: bool, cameras_on: bool = True, depth: bool = False) -> list[Any]:
    """n simulators from one env config: worker processes (`processes`) or PyBullet clients in this process."""
    if n < 1:
        raise ValueError(f"number of CALVIN envs must be >= 1, got {n}")
    if processes:
        sims: list[Any] = []
        try:
            for _ in range(n):
                sims.append(WorkerSim(cfg, cameras_on=cameras_on, depth=depth))
        except BaseException:
            for s in sims:
                s.close()
            raise
        return sims
    return [LocalSim(cfg, cameras_on=cameras_on, depth=depth) for _ in range(n)]
