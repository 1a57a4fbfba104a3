"""The registry of `vampo` subcommands: one `Command` per line of `COMMANDS`, in the order of `vampo --help`.

A stage command takes `--preset NAME` (a file of `vampo/configs/` or a YAML path), `--out DIR`, `--resume` where the
stage resumes, `--env NAME` where the stage runs in an environment, and `key=value` overrides; it loads the
stage's config class and calls its function with them. Modules are named by strings and imported only when their
command runs.
"""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vampo.envs.protocol import env_names  # numpy only: the registry lists the environments, nothing is imported

ENVS = tuple(env_names())


class Command:
    """A subcommand: `add_arguments(parser)` and `run(args) -> printable result or exit code`."""

    name: str
    help: str
    description: str | None = None
    group: str | None = None
    group_help: str | None = None

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        raise NotImplementedError

    def run(self, args: argparse.Namespace) -> Any:
        raise NotImplementedError


@dataclass
class StageCommand(Command):
    """A stage of `vampo.pipeline`: config class `module.config`, function `module.function(cfg, out, ...)`."""

    name: str
    module: str
    config: str
    function: str
    help: str
    resume: bool = True  # has --resume (demo and ablate always resume their own folder)
    env: str | None = None  # with --env: how it is applied ("evaluate": env.name, "demo": every part's name)
    # Flags that are shorthand for overrides: (flag, override key, help); a flag without a value sets "false".
    aliases: tuple[tuple[str, str, str], ...] = ()
    summary: Callable[[Any], Any] | None = None  # what is printed (JSON) from the function's return value
    description: str | None = None
    group: str | None = None
    group_help: str | None = None
    presets: str = "smoke | full (see vampo/configs/), or a YAML file"

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        if self.env:
            p.add_argument("--env", choices=ENVS, default=None, help="environment (default tabletop)")
        p.add_argument("--preset", default="smoke", help=f"{self.presets} (default smoke)")
        p.add_argument("--out", required=True, help="run folder (run.json, config.yaml, metrics.jsonl, outputs)")
        if self.resume:
            p.add_argument("--resume", action="store_true", help="continue the run in OUT (same settings)")
        for flag, key, help_ in self.aliases:
            if key.endswith("=false"):
                p.add_argument(flag, action="store_true", help=help_)
            else:
                p.add_argument(flag, metavar="PATH", help=help_)
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. loop.steps=100")

    def run(self, args: argparse.Namespace) -> Any:
        from vampo.config import load_config

        mod = importlib.import_module(self.module)
        overrides = list(args.overrides)
        for flag, key, _ in self.aliases:
            value = getattr(args, flag.lstrip("-").replace("-", "_"))
            if key.endswith("=false"):
                if value:
                    overrides.insert(0, key)
            elif value is not None:
                overrides.insert(0, f"{key}={value}")
        stage = mod.STAGE
        env = getattr(args, "env", None)
        if env is not None:
            stage = stage if env == "tabletop" else f"{stage}_{env}"
            overrides = _env_overrides(self.env, env) + overrides
        cfg = load_config(getattr(mod, self.config), args.preset, overrides, stage=stage)
        kwargs = {"resume": args.resume} if self.resume else {}
        result = getattr(mod, self.function)(cfg, args.out, **kwargs)
        if not result:  # a torchrun rank other than 0 has nothing to print
            return None
        return self.summary(result) if self.summary is not None else result


def _env_overrides(kind: str, env: str) -> list[str]:
    """What `--env NAME` sets beside picking the presets."""
    if kind == "evaluate":
        return [f"env.name={env}"]
    return [f"env={env}", f"train_data.name={env}", f"val_data.name={env}", f"evaluate.env.name={env}"]


def _out(result: Any) -> dict[str, Any]:
    return result if isinstance(result, dict) else {"out": str(result)}


def _evaluate_summary(res: dict[str, Any]) -> dict[str, Any]:
    if res["metric"] == "chains":
        keys = ("env", "policy", "success_in_a_row", "avg_len", "avg_len_ci95", "num_chains")
        return {k: res[k] for k in keys}
    per_task = {t: v["success_rate"] for t, v in res["per_task"].items()}
    return {"env": res["env"], "policy": res["policy"], "mean_success": res["mean_success"], "per_task": per_task,
            "episodes_per_task": res["episodes_per_task"]}  # fmt: skip


def _rows(keys: tuple[str, ...]) -> Callable[[dict[str, Any]], dict[str, Any]]:
    def summary(report: dict[str, Any]) -> dict[str, Any]:
        return {"rows": [{k: r.get(k) for k in keys if k in r} for r in report["rows"]], "wall_s": report["wall_s"]}

    return summary


def _er_summary(res: dict[str, dict[str, Any]]) -> dict[str, Any]:
    from vampo.pipeline.analyze import SUMMARY_KEYS

    return {name: {k: r[k] for k in SUMMARY_KEYS} for name, r in res.items()}


# ---- data ----------------------------------------------------------------------------------------------------

# `vampo data generate` flags → the environment's generation settings (a flag a setting lacks is refused).
_GENERATE_FLAGS = (
    ("--split", str, "split folder name (default training)"),
    ("--scenes", str, "tabletop scene variants, e.g. A B C (default A B C)"),
    ("--tasks", str, "metaworld: mt10 | mt50 | name,name,... (default mt10)"),
    ("--episodes", int, "episodes to record: tabletop chains, metaworld successful runs (round-robin over tasks)"),
    ("--chain-len", int, "tabletop: subtasks per chain (default 5)"),
    ("--seed", int, "fixes start states, chains and expert noise (default 0)"),
    ("--image-size", int, "static camera size (default 64; CALVIN 200)"),
    ("--gripper-size", int, "gripper camera size (default 32; CALVIN 84)"),
    ("--max-steps", int, "step budget per subtask (tabletop, 360) or per episode (metaworld, 500)"),
    ("--batch", int, "episodes executed together (tabletop 16, metaworld 10)"),
    ("--noise", float, "expert action noise (default 0.1)"),
    ("--paraphrases", str, "tabletop instruction set: train | eval (default train)"),
)


@dataclass
class GenerateCommand(Command):
    name: str = "generate"
    help: str = "record expert demonstrations of an environment in the CALVIN layout"
    group: str = "data"
    group_help: str = "generate or check datasets in the CALVIN layout"
    description: str | None = None

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", required=True, help="dataset root; the split is written to OUT/SPLIT")
        p.add_argument("--env", choices=ENVS, default="tabletop", help="environment (default tabletop)")
        for flag, kind, help_ in _GENERATE_FLAGS:
            nargs = "+" if flag == "--scenes" else None
            p.add_argument(flag, type=kind, nargs=nargs, default=None, help=help_)
        p.add_argument("--overwrite", action="store_true", help="replace a split this command wrote earlier")
        p.add_argument("--resume", action="store_true", help="continue an interrupted run with the same settings")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="other settings, e.g. static_camera=corner")

    def run(self, args: argparse.Namespace) -> Any:
        import dataclasses

        from vampo.config import apply_overrides, apply_values
        from vampo.envs.protocol import GenerateSettings, get_env

        env = get_env(args.env)
        if args.scenes:  # `--scenes A B suite=fixtures`: nargs="+" swallows the KEY=VALUE that follow the scenes
            args.overrides = [s for s in args.scenes if "=" in s] + list(args.overrides)
            args.scenes = [s for s in args.scenes if "=" not in s]
            if not args.scenes:
                raise ValueError(f"--scenes: no scene name before {args.overrides[0]!r} (e.g. --scenes A B C D)")
        cls = GenerateSettings.choose(args.env)
        known = {f.name for f in dataclasses.fields(cls)}
        given = {}
        for flag, _, _ in _GENERATE_FLAGS:
            key = flag.lstrip("-").replace("-", "_")
            value = getattr(args, key)
            if value is None:
                continue
            if key not in known:
                settings = sorted(known - {"name"})
                raise ValueError(f"{flag}: not a setting of --env {args.env} (its settings: {settings})")
            given[key] = value.split(",") if key == "tasks" else value
        settings = apply_values(cls(), given, "command-line flags")
        settings = apply_overrides(settings, list(args.overrides), "command-line override")
        return env.generate(args.out, settings, None, progress=not args.no_progress, overwrite=args.overwrite,
                            resume=args.resume)  # fmt: skip


@dataclass
class CheckCommand(Command):
    name: str = "check"
    help: str = "validate a split folder and print a JSON summary"
    group: str = "data"
    group_help: str = "generate or check datasets in the CALVIN layout"
    description: str | None = None

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("path", help="split folder (the one holding ep_start_end_ids.npy)")
        p.add_argument("--every", type=int, default=1, help="open every N-th frame only (default: all)")

    def run(self, args: argparse.Namespace) -> Any:
        from vampo.data.check import check_split

        if args.every < 1:
            raise ValueError(f"--every must be >= 1, got {args.every}")
        return check_split(args.path, every=args.every)


@dataclass
class SelfcheckCommand(Command):
    name: str = "selfcheck"
    help: str = "check the samplers against the closed-form Gaussian denoiser"
    description: str | None = None
    group: str | None = None
    group_help: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--samples", type=int, default=20000, help="samples per sampler (default 20000)")
        p.add_argument("--steps", type=int, default=18, help="Karras steps (default 18)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--json", action="store_true", help="print the rows as one JSON line instead of a table")

    def run(self, args: argparse.Namespace) -> Any:
        from vampo.diffusion.selfcheck import selfcheck_rows

        if args.samples < 2 or args.steps < 1:
            raise ValueError("--samples must be >= 2 and --steps >= 1")
        rows = selfcheck_rows(args.samples, args.steps, args.seed)
        if args.json:
            print(json.dumps(rows))
            return 0
        print(f"x0 ~ N(0.3, 0.5²), Karras {args.steps} steps σ ∈ [0.002, 80], {args.samples} samples")
        print(f"{'sampler':<12} {'mean':>8} {'exact':>8} {'std':>8} {'exact':>8} {'rel.err':>8}")
        for r in rows:
            print(f"{r['sampler']:<12} {r['mean']:8.4f} {r['mean_exact']:8.4f} {r['std']:8.4f} "
                  f"{r['std_exact']:8.4f} {r['std_rel_err']:8.2%}")  # fmt: skip
        worst = max(r["std_rel_err"] for r in rows)
        ok = worst < 0.02
        print(f"{'PASS' if ok else 'FAIL'}: worst std error {worst:.2%} (tolerance 2%)")
        return 0 if ok else 1


@dataclass
class ConvertVPPCommand(Command):
    name: str = "vpp"
    help: str = "convert VPP's (or VAMPO's) released checkpoint into a vampo policy folder"
    group: str = "convert"
    group_help: str = "convert released checkpoints into vampo's layout"
    description: str | None = (
        "Reads the SVD pipeline folder (unet/, vae/), VPP's policy .pt ({'model': state_dict, 'args': cfg}; its "
        "hydra config is read without running code) and the CLIP text folder VPP was given as text_encoder_path; "
        "writes a self-contained policy folder (VideoActionPolicy.from_pretrained(OUT))."
    )

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--svd", required=True, help="diffusers StableVideoDiffusionPipeline folder (unet/, vae/)")
        p.add_argument("--policy", required=True, help="VPP's policy checkpoint (last.pt or {step}_{loss}.pt)")
        p.add_argument("--clip", required=True, help="local CLIP text model folder (clip-vit-base-patch32)")
        p.add_argument("--out", required=True, help="new policy folder to write")

    def run(self, args: argparse.Namespace) -> Any:
        from vampo.models.vpp.convert import CONVERSION_JSON, convert_vpp_checkpoint

        out = convert_vpp_checkpoint(args.policy, args.svd, args.clip, args.out)
        record = json.loads((out / CONVERSION_JSON).read_text())
        return {"out": str(out), "mapped": record["mapped"], "dropped": len(record["dropped"])}


# The stages `vampo plan` sizes (vampo.pipeline.plan.STAGE_NAMES; listed here so that `vampo --help` imports no torch).
PLAN_STAGES = ("post-train", "pretrain-vpm", "train-agm")


@dataclass
class PlanCommand(Command):
    name: str = "plan"
    help: str = "per-rank GPU memory of a training stage (weights, gradients, AdamW, EMA, activations) before launch"
    description: str | None = (
        "Resolves the stage's config (--preset + key=value overrides, as the stage does), builds its models on the "
        "meta device and counts weights, gradients, AdamW moments, EMA/KL-reference copies and frozen parts exactly; "
        "activations are measured by running the stage's forward/backward code on fake tensors at the config's "
        "shapes. Says whether the per-rank peak fits 80 / 40 / 24 GB. No GPU, weights or data needed."
    )
    group: str | None = None
    group_help: str | None = None

    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--stage", required=True, choices=PLAN_STAGES, help="the training stage to plan")
        p.add_argument("--preset", default="smoke", help="the stage's preset (smoke | full | svd | vpp | ...) or a "
                       "YAML file (default smoke)")  # fmt: skip
        p.add_argument("--vpm", default=None, metavar="PRESET|DIR",
                       help="the VPM to size: a preset (tiny, svd) or a VPM folder (its config.json files are read, "
                       "not its weights); replaces post-train's policy, pretrain-vpm's init, train-agm's "
                       "vpm")  # fmt: skip
        p.add_argument("--json", action="store_true", help="print the plan as one JSON line instead of a table")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. grpo.group_size=4")

    def run(self, args: argparse.Namespace) -> Any:
        from vampo.pipeline.plan import format_plan, plan_stage

        plan = plan_stage(args.stage, args.preset, list(args.overrides), vpm=args.vpm)
        print(json.dumps(plan.to_json()) if args.json else format_plan(plan))
        return 0


# ---- the registry ----------------------------------------------------------------------------------------------

P = "vampo.pipeline."
COMMANDS: list[Command] = [
    SelfcheckCommand(),
    GenerateCommand(),
    CheckCommand(),
    ConvertVPPCommand(),
    PlanCommand(),
    StageCommand("encode", P + "encode", "EncodeConfig", "encode", "encode a CALVIN-layout split into a latent cache",
                 summary=_out),  # fmt: skip
    StageCommand("train-vae", P + "train_vae", "TrainVAEConfig", "train_vae", "train the tiny VAE on frames"),
    StageCommand("pretrain-vpm", P + "pretrain_vpm", "PretrainVPMConfig", "pretrain_vpm",
                 "pretrain the VPM with L_video (EDM weighting, text dropout)",
                 presets="smoke | full | svd, or a YAML file"),  # fmt: skip
    StageCommand("train-agm", P + "train_agm", "TrainAGMConfig", "train_agm",
                 "train Video Former + AGM on first-step features of a frozen VPM",
                 presets="smoke | full | pooled | retrain | vpp, or a YAML file"),  # fmt: skip
    StageCommand("post-train", P + "post_train", "PostTrainConfig", "post_train",
                 "GRPO post-training of the VPM (paper Algorithm 1, group-shared first step)",
                 description="GRPO post-training of the video prediction model. Multi-process: torchrun "
                 "--standalone --nproc_per_node N -m vampo post-train ...",
                 aliases=(("--vpm", "policy", "diffusers-layout VPM folder (sets policy=PATH)"),
                          ("--latents", "latents", "latent cache folder of training windows (sets latents=PATH)"),
                          ("--no-share-first-step", "grpo.share_first_step=false",
                           "recompute the first step per sample (the reference code's way; same loss, G× slower)")),
                 presets="smoke (toy) | toy | full (shipped tiny VPM) | svd, or a YAML file"),  # fmt: skip
    StageCommand("evaluate", P + "evaluate", "EvaluateConfig", "evaluate",
                 "closed-loop evaluation: CALVIN's chain protocol (tabletop, real CALVIN) or per-task success",
                 env="evaluate", summary=_evaluate_summary,
                 description="policy=shipped|shipped:suite|expert|random|PATH, vpm=PATH, env.*=... (the "
                 "environment's settings). Presets: evaluate_*.yaml, evaluate_<env>_*.yaml."),  # fmt: skip
    StageCommand("er", P + "analyze", "AnalyzeERConfig", "analyze_er",
                 "effective rank of J = ∂a/∂v at evaluation states, per policy (Avg ER, Avg ERR, entropy ER)",
                 summary=_er_summary, group="analyze", group_help="analyses of trained policies (er: coupling)",
                 description="'policies={base: shipped, post: PATH}' (each value shipped or a policy folder), "
                 "'vpm={post: VPM_PATH}', states=N, projection_dim=P, latents=PATH (states from a latent cache)."),
    StageCommand("demo", P + "demo", "DemoConfig", "demo",
                 "the whole method in one environment: post-train, retrain the AGM, evaluate, report",
                 resume=False, env="demo",
                 summary=_rows(("name", "success_in_a_row", "avg_len", "mean_success", "latent_l1", "latent_cos",
                                "action_mse", "avg_er", "avg_err")),
                 description="Writes DIR/report.json and DIR/report.md; re-running with the same --out resumes "
                 "(and refuses changed settings). Presets: demo_*.yaml, demo_<env>_*.yaml."),  # fmt: skip
    StageCommand("ablate", P + "ablate", "AblateConfig", "ablate",
                 "the paper's ablations at our scale (steps, GRPO vs DDPO, 1- vs 5-step SDE, latent vs pixel reward)",
                 resume=False, summary=_rows(("name", "latent_l1", "latent_cos", "avg_len", "mean_success")),
                 description="Writes DIR/ablation.json and DIR/ablation.md; re-running with the same --out "
                 "resumes."),  # fmt: skip
]
