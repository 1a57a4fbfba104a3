"""Does every bad input get one clear error? A sweep of bad inputs over every `vampo` subcommand.

Each case runs `vampo.cli.main(argv)` in this process, in a fresh folder, and is classified:
- `clear`: exit code 2, one `vampo …: error:` line on stderr that contains the expected fragment (the file, key or
  value at fault), no traceback;
- `unclear`: exit code 2 but the fragment is missing from the message;
- `traceback`: an exception escaped the command line (or exit code 1);
- `silent`: exit code 0 — a bad input that was accepted.
A case may also check that a folder it names is left exactly as it was (nothing overwritten or deleted).

    python experiments/bad_inputs.py            # ≈ 3 min on 2 cores; one line per case, then one JSON line
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@dataclass
class Case:
    name: str
    argv: Callable[[Path], list[str]]  # the command line, given the case's folder
    expect: str  # a fragment the error line must contain
    setup: Callable[[Path], None] | None = None  # prepares files in the case's folder
    untouched: str | None = None  # a path (relative to the folder) that must be unchanged afterwards


@dataclass
class Fixtures:
    """Shared inputs built once: a small tabletop split, a latent cache, the shipped policy's VPM."""

    root: Path
    split: Path = field(init=False)
    cache: Path = field(init=False)
    vpm: Path = field(init=False)

    def build(self) -> Fixtures:
        from vampo.cli import main
        from vampo.models.assets import shipped_policy_dir

        self.split = self.root / "data" / "training"
        main(["data", "generate", "--out", str(self.root / "data"), "--episodes", "1", "--chain-len", "1",
              "--batch", "1", "--no-progress"])  # fmt: skip
        self.vpm = shipped_policy_dir() / "vpm"
        self.cache = self.root / "cache"
        main(["encode", "--preset", "smoke", "--out", str(self.cache), f"data={self.split}", f"vae={self.vpm}",
              "limit=4", "every=1"])  # fmt: skip
        return self


def _copy_split(fx: Fixtures, d: Path) -> Path:
    shutil.copytree(fx.split, d / "split")
    return d / "split"


def _payload_annotations(split: Path, marker: Path) -> None:
    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    path = split / "lang_annotations" / "auto_lang_ann.npy"
    np.save(path, np.array({"language": {"ann": [Payload()]}}, dtype=object), allow_pickle=True)


def _vpm_without(fx: Fixtures, d: Path, key: str) -> Path:
    out = d / "vpm"
    shutil.copytree(fx.vpm, out)
    meta = json.loads((out / "vampo_vpm.json").read_text())
    del meta["cond"][key]
    (out / "vampo_vpm.json").write_text(json.dumps(meta))
    return out


def _vpp_inputs(d: Path, model: dict | None = None, args: object = None) -> None:
    """Empty `svd/` and `clip/` folders and a VPP-style `last.pt` holding `model` (and `args`)."""
    import torch

    (d / "svd").mkdir()
    (d / "clip").mkdir()
    torch.save({"model": model or {}, "args": args}, d / "last.pt")


def cases(fx: Fixtures) -> list[Case]:
    s, c, v = str(fx.split), str(fx.cache), str(fx.vpm)
    toy = ["post-train", "--preset", "smoke", "loop.progress=false", "toy.pretrain.steps=1", "eval_size=1",
           "loop.steps=1"]  # fmt: skip

    def post(*extra: str) -> Callable[[Path], list[str]]:
        return lambda d: [*toy, "--out", str(d / "run"), *extra]

    def stage(cmd: str, *extra: str, preset: str = "smoke") -> Callable[[Path], list[str]]:
        return lambda d: [cmd, "--preset", preset, "--out", str(d / "run"), *extra]

    def file_in(d: Path) -> None:
        (d / "run").write_text("a file")

    def foreign(d: Path) -> None:
        (d / "run").mkdir()
        (d / "run" / "mine.txt").write_text("keep")

    def finished_post(d: Path) -> None:
        from vampo.cli import main

        main([*toy, "--out", str(d / "run")])

    def conv(d: Path) -> list[str]:
        return ["convert", "vpp", "--svd", str(d / "svd"), "--policy", str(d / "last.pt"), "--clip", str(d / "clip"),
                "--out", str(d / "out")]  # fmt: skip

    def torch_zeros():
        import torch

        return torch.zeros(2)

    def torn_pt(d: Path) -> None:
        _vpp_inputs(d, {"Video_Former.latents": torch_zeros()})
        (d / "last.pt").write_bytes((d / "last.pt").read_bytes()[:100])

    def payload_pt(d: Path) -> None:
        class Payload:
            def __reduce__(self):
                return (Path.touch, (d / "PWNED",))

        _vpp_inputs(d, {"Video_Former.latents": torch_zeros()}, Payload())

    def foreign_out(d: Path) -> None:
        _vpp_inputs(d)
        (d / "out").mkdir()
        (d / "out" / "mine.txt").write_text("keep")

    def truncated_frame(d: Path) -> None:
        split = _copy_split(fx, d)
        f = sorted(split.glob("episode_*.npz"))[1]
        f.write_bytes(f.read_bytes()[:200])

    def bad_actions(d: Path) -> None:
        split = _copy_split(fx, d)
        f = sorted(split.glob("episode_*.npz"))[2]
        arrs = dict(np.load(f))
        arrs["rel_actions"] = arrs["rel_actions"][:6]
        np.savez(f, **arrs)

    def nan_actions(d: Path) -> None:
        split = _copy_split(fx, d)
        f = sorted(split.glob("episode_*.npz"))[2]
        arrs = dict(np.load(f))
        arrs["rel_actions"] = arrs["rel_actions"] * np.nan
        np.savez(f, **arrs)

    def payload(d: Path) -> None:
        _payload_annotations(_copy_split(fx, d), d / "PWNED")

    def truncated_ann(d: Path) -> None:
        split = _copy_split(fx, d)
        p = split / "lang_annotations" / "auto_lang_ann.npy"
        p.write_bytes(p.read_bytes()[:100])

    def missing_frame(d: Path) -> None:
        split = _copy_split(fx, d)
        sorted(split.glob("episode_*.npz"))[3].unlink()

    def bad_ids(d: Path) -> None:
        split = _copy_split(fx, d)
        np.save(split / "ep_start_end_ids.npy", np.array([[0.5, 3.5]]))

    def bad_yaml(d: Path) -> None:
        (d / "p.yaml").write_text("loop: [unclosed\n")

    def pickled_ckpt(d: Path) -> None:  # a run folder whose checkpoint state is a pickle, not JSON
        finished_post(d)
        ck = sorted((d / "run" / "checkpoints").glob("step_*"))[-1]
        (ck / "state.json").write_bytes(pickle.dumps({"step": 1}))

    out: list[Case] = [
        # ---- the parser and the presets
        Case("unknown preset", stage("train-vae", preset="huge"), "unknown preset 'huge'"),
        Case("missing preset file", stage("train-vae", preset="nope.yaml"), "config file not found: nope.yaml"),
        Case("invalid preset YAML", lambda d: ["train-vae", "--preset", str(d / "p.yaml"), "--out", str(d / "r")],
             "not valid YAML", setup=bad_yaml),
        Case("override without =", stage("train-vae", "loop.steps"), "'loop.steps' is not of the form key=value"),
        Case("unknown override key", stage("train-vae", "loop.stepz=3"), "unknown key(s) ['loop.stepz']"),
        Case("wrongly typed override", stage("train-vae", "loop.steps=many"), "'loop.steps' must be an integer"),
        Case("--out is a file", stage("train-vae", f"data={s}"), "is a file", setup=file_in),
        Case("--out not ours", stage("train-vae", f"data={s}"), "is not empty (mine.txt)", setup=foreign,
             untouched="run"),
        # ---- selfcheck
        Case("selfcheck samples 1", lambda d: ["selfcheck", "--samples", "1"], "--samples must be >= 2"),
        Case("selfcheck steps 0", lambda d: ["selfcheck", "--steps", "0"], "--steps"),
        # ---- data generate / check
        Case("generate episodes 0", lambda d: ["data", "generate", "--out", str(d), "--episodes", "0"],
             "episodes must be >= 1"),
        Case("generate unknown scene", lambda d: ["data", "generate", "--out", str(d), "--scenes", "Z"],
             "unknown ['Z']"),
        Case("generate chain 0", lambda d: ["data", "generate", "--out", str(d), "--chain-len", "0"], "chain_len"),
        Case("generate batch 0", lambda d: ["data", "generate", "--out", str(d), "--batch", "0"], "batch"),
        Case("generate image 0", lambda d: ["data", "generate", "--out", str(d), "--image-size", "0"], "image_size"),
        Case("generate noise -1", lambda d: ["data", "generate", "--out", str(d), "--noise", "-1"], "noise"),
        Case("generate paraphrases", lambda d: ["data", "generate", "--out", str(d), "--paraphrases", "x"],
             "paraphrases"),
        Case("generate split a/b", lambda d: ["data", "generate", "--out", str(d), "--split", "a/b"], "split"),
        Case("generate tabletop --tasks", lambda d: ["data", "generate", "--out", str(d), "--tasks", "mt10"],
             "--tasks: not a setting of --env tabletop"),
        Case("generate calvin", lambda d: ["data", "generate", "--env", "calvin", "--out", str(d)],
             "does not generate data"),
        Case("generate unknown override", lambda d: ["data", "generate", "--out", str(d), "colour=red"],
             "unknown key(s) ['colour']"),
        Case("generate into foreign folder", lambda d: ["data", "generate", "--out", str(d), "--split", "run"],
             "is not empty (mine.txt)", setup=foreign, untouched="run"),
        Case("generate overwrite foreign", lambda d: ["data", "generate", "--out", str(d), "--split", "run",
                                                      "--overwrite"],
             "replaces only a split written by", setup=foreign, untouched="run"),
        Case("check missing folder", lambda d: ["data", "check", str(d / "nope")], "nope"),
        Case("check a file", lambda d: ["data", "check", str(d / "run")], "run", setup=file_in),
        Case("check not a split", lambda d: ["data", "check", str(d)], "ep_start_end_ids.npy"),
        Case("check truncated frame", lambda d: ["data", "check", str(d / "split")], ".npz", setup=truncated_frame),
        Case("check payload annotations", lambda d: ["data", "check", str(d / "split")], "refusing to unpickle",
             setup=payload),
        Case("check truncated annotations", lambda d: ["data", "check", str(d / "split")], "auto_lang_ann.npy",
             setup=truncated_ann),
        Case("check missing frame", lambda d: ["data", "check", str(d / "split")], ".npz", setup=missing_frame),
        Case("check float episode ids", lambda d: ["data", "check", str(d / "split")], "ep_start_end_ids.npy",
             setup=bad_ids),
        Case("check bad actions", lambda d: ["data", "check", str(d / "split")], "rel_actions", setup=bad_actions),
        Case("check every 0", lambda d: ["data", "check", s, "--every", "0"], "--every must be >= 1"),
        # ---- encode
        Case("encode vae empty", stage("encode", f"data={s}"), "'vae' is empty"),
        Case("encode vae missing", stage("encode", f"data={s}", "vae=/nope/vae"), "/nope/vae"),
        Case("encode data missing", stage("encode", "data=/nope/split", f"vae={v}"), "/nope/split"),
        Case("encode num_frames 0", stage("encode", f"data={s}", f"vae={v}", "num_frames=0"), "'num_frames'"),
        Case("encode every 0", stage("encode", f"data={s}", f"vae={v}", "every=0"), "'every'"),
        Case("encode limit -1", stage("encode", f"data={s}", f"vae={v}", "limit=-1"), "'limit'"),
        Case("encode short actions", lambda d: ["encode", "--preset", "smoke", "--out", str(d / "run"),
                                                f"data={d / 'split'}", f"vae={v}"], "rel_actions", setup=bad_actions),
        Case("encode NaN actions", lambda d: ["encode", "--preset", "smoke", "--out", str(d / "run"),
                                              f"data={d / 'split'}", f"vae={v}"], "rel_actions", setup=nan_actions),
        Case("encode payload", lambda d: ["encode", "--preset", "smoke", "--out", str(d / "run"),
                                          f"data={d / 'split'}", f"vae={v}"], "refusing to unpickle", setup=payload),
        # ---- train-vae
        Case("vae data empty", stage("train-vae"), "'data' is empty"),
        Case("vae data missing", stage("train-vae", "data=/nope/split"), "/nope/split"),
        Case("vae steps 0", stage("train-vae", f"data={s}", "loop.steps=0"), "loop.steps"),
        Case("vae log_every 0", stage("train-vae", f"data={s}", "loop.log_every=0"), "loop.log_every"),
        Case("vae cameras empty", stage("train-vae", f"data={s}", "cameras=[]"), "'cameras' is empty"),
        Case("vae unknown model", stage("train-vae", f"data={s}", "model=huge"), "huge"),
        Case("vae lr negative", stage("train-vae", f"data={s}", "loop.lr=-1"), "loop.lr"),
        Case("vae device cuda", stage("train-vae", f"data={s}", "loop.device=cuda"), "CUDA is not available"),
        # ---- pretrain-vpm
        Case("pretrain latents empty", stage("pretrain-vpm"), "'latents' is empty"),
        Case("pretrain latents missing", stage("pretrain-vpm", "latents=/nope/cache"), "/nope/cache"),
        Case("pretrain unknown init", stage("pretrain-vpm", f"latents={c}", "heldout=1", "init=huge"), "huge"),
        Case("pretrain heldout -1", stage("pretrain-vpm", f"latents={c}", "heldout=-1"), "'heldout'"),
        Case("pretrain heldout too many", stage("pretrain-vpm", f"latents={c}", "heldout=99"), "heldout=99"),
        Case("pretrain text_dropout 2", stage("pretrain-vpm", f"latents={c}", "text_dropout=2"), "'text_dropout'"),
        Case("pretrain p_std 0", stage("pretrain-vpm", f"latents={c}", "heldout=1", f"init={v}", "p_std=0"), "p_std"),
        Case("pretrain eval_every -1", stage("pretrain-vpm", f"latents={c}", "loop.eval_every=-1"),
             "loop.eval_every"),
        Case("pretrain vpm json without sigma_data",
             lambda d: ["pretrain-vpm", "--preset", "smoke", "--out", str(d / "run"), f"latents={c}",
                        "heldout=1", f"init={_vpm_without(fx, d, 'sigma_data')}"], "'cond.sigma_data'"),
        # ---- train-agm
        Case("agm vpm empty", stage("train-agm", f"latents={c}"), "'vpm' is empty"),
        Case("agm vpm missing", stage("train-agm", f"latents={c}", "heldout=1", "vpm=/nope/vpm"), "/nope/vpm"),
        Case("agm latents missing", stage("train-agm", "latents=/nope/cache", f"vpm={v}"), "/nope/cache"),
        Case("agm unknown policy", stage("train-agm", f"latents={c}", "heldout=1", f"vpm={v}", "policy=huge"), "huge"),
        Case("agm init missing", stage("train-agm", f"latents={c}", "heldout=1", f"vpm={v}", "init=/nope/policy"),
             "/nope/policy"),
        Case("agm stride 0", stage("train-agm", f"latents={c}", f"vpm={v}", "window_stride=0"), "'window_stride'"),
        Case("agm max_windows -1", stage("train-agm", f"latents={c}", f"vpm={v}", "max_windows=-1"), "'max_windows'"),
        Case("agm init and policy disagree", stage("train-agm", f"latents={c}", f"vpm={v}", "init=shipped",
                                                   "policy=tiny", "heldout=1"), "disagree"),
        # ---- post-train
        Case("post group 1", post("grpo.group_size=1"), "grpo.group_size"),
        Case("post minibatches 3", post("grpo.num_minibatches=3"), "grpo.num_minibatches"),
        Case("post steps 0", post("loop.steps=0"), "loop.steps"),
        Case("post checkpoint_every 0", post("loop.checkpoint_every=0"), "loop.checkpoint_every"),
        Case("post unknown reward", post("grpo.reward=joy"), "unknown reward 'joy'"),
        Case("post policy missing", post("policy=/nope/vpm"), "/nope/vpm"),
        Case("post latents missing", post("latents=/nope/cache"), "/nope/cache"),
        Case("post stochastic 99", post("grpo.stochastic_steps=99"), "grpo.stochastic_steps"),
        Case("post clip 2", post("grpo.clip_range=2"), "grpo.clip_range"),
        Case("post grad_accum 3", post("loop.grad_accum=3"), "loop.grad_accum"),
        Case("post wandb without wandb", post("loop.wandb=offline"), "pip install wandb"),
        Case("post tail_chunk -1", post("grpo.tail_chunk=-1"), "grpo.tail_chunk"),
        Case("post lora rank -1", post("lora.rank=-1"), "lora.rank"),
        Case("post lora on the toy", post("lora.rank=4"), "lora.rank"),
        Case("post optimizer sgd", post("loop.optimizer=sgd"), "loop.optimizer"),
        Case("post dist timeout 0", post("loop.dist_timeout_s=0"), "loop.dist_timeout_s"),
        Case("post finished, no --resume", post(), "pass --resume", setup=finished_post, untouched="run"),
        Case("post resume changed lr", post("loop.lr=1", "--resume"), "loop.lr: 0.0003 → 1.0", setup=finished_post,
             untouched="run"),
        Case("post pickled checkpoint state", post("loop.steps=2", "--resume"), "state.json", setup=pickled_ckpt),
        Case("post latents too few", post(f"latents={c}", "eval_size=8", "policy=tiny_vpm"), "eval_size=8"),
        # ---- evaluate
        Case("evaluate policy missing", stage("evaluate", "policy=/nope/policy"), "/nope/policy"),
        Case("evaluate unknown env", stage("evaluate", "env.name=mars"), "unknown environment 'mars'"),
        Case("evaluate chains 0", stage("evaluate", "policy=random", "env.num_chains=0"), "env.num_chains"),
        Case("evaluate unknown scene", stage("evaluate", "policy=random", "env.scenes=[Z]"), "env.scenes"),
        Case("evaluate batch 0", stage("evaluate", "policy=random", "env.batch=0"), "env.batch"),
        Case("evaluate record -1", stage("evaluate", "policy=random", "record=-1"), "'record'"),
        Case("evaluate vpm for expert", stage("evaluate", "policy=expert", "vpm=/x"), "has no VPM to replace"),
        Case("evaluate calvin no dataset", lambda d: ["evaluate", "--env", "calvin", "--out", str(d / "run"),
                                                     "policy=random"], "dataset_path"),
        Case("evaluate into post-train's folder", stage("evaluate", "policy=random", "--resume"),
             "holds a 'post_train' run", setup=finished_post, untouched="run"),
        Case("evaluate unknown env key", stage("evaluate", "env.tasks=mt10"), "unknown key(s) ['env.tasks']"),
        # ---- analyze er
        Case("er policies empty", lambda d: ["analyze", "er", "--out", str(d / "run"), "policies={}"],
             "'policies' is empty"),
        Case("er policy missing", lambda d: ["analyze", "er", "--out", str(d / "run"), "policies={a: /nope/p}"],
             "/nope/p"),
        Case("er vpm unknown name", lambda d: ["analyze", "er", "--out", str(d / "run"), "vpm={zz: /x}"], "zz"),
        Case("er states 0", lambda d: ["analyze", "er", "--out", str(d / "run"), "states=0"], "'states'"),
        Case("er projection 0", lambda d: ["analyze", "er", "--out", str(d / "run"), "projection_dim=0"],
             "'projection_dim'"),
        Case("er latents missing", lambda d: ["analyze", "er", "--preset", "smoke", "--out", str(d / "run"),
                                              "latents=/nope/cache"], "/nope/cache"),
        # ---- convert vpp
        Case("convert svd missing", lambda d: ["convert", "vpp", "--svd", "/nope/svd", "--policy", str(d / "last.pt"),
                                               "--clip", str(d / "clip"), "--out", str(d / "out")], "/nope/svd",
             setup=lambda d: _vpp_inputs(d)),
        Case("convert truncated .pt", conv, "not a torch.save zip archive", setup=torn_pt),
        Case("convert code in .pt", conv, "refused to unpickle", setup=payload_pt),
        Case("convert unexpected key", conv, "unexpected key(s) head.weight",
             setup=lambda d: _vpp_inputs(d, {"Video_Former.latents": torch_zeros(), "head.weight": torch_zeros()})),
        Case("convert missing module", conv, "no keys under model.inner_model.",
             setup=lambda d: _vpp_inputs(d, {"Video_Former.latents": torch_zeros()})),
        Case("convert into a foreign folder", conv, "not empty", setup=foreign_out, untouched="out"),
        # ---- demo and ablate
        Case("demo unknown env", stage("demo", "env=mars"), "unknown environment 'mars'"),
        Case("demo base missing", stage("demo", "base=/nope/policy"), "/nope/policy"),
        Case("demo init_vpm missing", lambda d: ["demo", "--env", "metaworld", "--preset", "smoke", "--out",
                                                 str(d / "run"), "init_vpm=/nope/vpm"], "'init_vpm'"),
        Case("demo mixed environments", stage("demo", "train_data.name=metaworld"), "'train_data.name'"),
        Case("demo heldout 0", stage("demo", "heldout=0"), "'heldout'"),
        Case("demo data missing", stage("demo", "data=/nope/root"), "/nope/root"),
        Case("demo er.latents", stage("demo", "er.latents=/x"), "'er.latents'"),
        Case("demo into post-train's folder", stage("demo"), "holds a 'post_train' run", setup=finished_post,
             untouched="run"),
        Case("ablate variants empty", stage("ablate", "variants={}"), "'variants' is empty"),
        Case("ablate bad variant key", stage("ablate", "variants={x: [grpo.nope=1]}"), "variants.x"),
        Case("ablate unknown demo preset", stage("ablate", "demo=huge"), "unknown preset 'huge'"),
    ]
    return out


def _snapshot(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
            and p.name != ".lock"}  # fmt: skip


def run_case(case: Case, folder: Path) -> dict:
    from vampo.cli import main

    folder.mkdir(parents=True)
    if case.setup is not None:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            case.setup(folder)
    before = _snapshot(folder / case.untouched) if case.untouched else None
    err, out = io.StringIO(), io.StringIO()
    t0 = time.time()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main(case.argv(folder))
    except SystemExit as e:  # argparse's own usage errors
        code = e.code if isinstance(e.code, int) else 1
    except BaseException:  # noqa: BLE001 — the point: anything that escapes is a traceback
        return {"case": case.name, "result": "traceback", "detail": traceback.format_exc().splitlines()[-1]}
    lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
    msg = lines[-1] if lines else err.getvalue().strip()[-300:]
    result = "silent" if code == 0 else "clear" if code == 2 and case.expect in msg else (
        "traceback" if code == 1 or "Traceback" in err.getvalue() else "unclear")  # fmt: skip
    if before is not None and _snapshot(folder / case.untouched) != before:
        result = "data lost"
    return {"case": case.name, "result": result, "code": code, "detail": msg[:240], "s": round(time.time() - t0, 1)}


def main() -> None:
    import logging

    logging.disable(logging.WARNING)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            fx = Fixtures(root / "fixtures").build()
        rows = []
        for i, case in enumerate(cases(fx)):
            row = run_case(case, root / f"case_{i:03d}")
            rows.append(row)
            print(f"{row['result']:>9}  {case.name}: {row['detail']}", file=sys.stderr)
        if any((root / f"case_{i:03d}" / "PWNED").exists() for i in range(len(rows))):
            rows.append({"case": "payload marker", "result": "code ran"})
    counts = {k: sum(r["result"] == k for r in rows) for k in ("clear", "unclear", "traceback", "silent",
                                                                "data lost", "code ran")}  # fmt: skip
    bad = [r for r in rows if r["result"] != "clear"]
    print(json.dumps({"experiment": "bad_inputs", "cases": len(rows), **counts, "not_clear": bad,
                      "wall_s": round(time.time() - t0, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
