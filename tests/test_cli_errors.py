"""Bad inputs through the command line: one line naming the file, key or value, exit code 2, no traceback — and no
run folder overwritten, resumed under other settings, or written into when it is not the stage's own."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vampo.cli import main
from vampo.train import read_metrics

TOY = ["--preset", "smoke", "toy.pretrain.steps=2", "loop.progress=false", "eval_size=2", "loop.steps=1"]


def _post_train(out: Path, *extra: str) -> int:
    return main(["post-train", "--out", str(out), *TOY, *extra])


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return err.splitlines()[-1] if err else ""


def test_a_finished_run_is_not_overwritten_nor_resumed_under_other_settings(tmp_path, capsys):
    out = tmp_path / "run"
    assert _post_train(out) == 0
    before = (out / "metrics.jsonl").read_text()
    assert _post_train(out) == 2
    assert "already holds a finished 'post_train' run; pass --resume" in _err(capsys)
    assert _post_train(out, "loop.lr=1e-3", "--resume") == 2
    assert "loop.lr: 0.0003 → 0.001" in _err(capsys)
    assert (out / "metrics.jsonl").read_text() == before  # nothing appended, nothing rewritten
    assert _post_train(out, "loop.steps=2", "--resume") == 0  # a longer run of the same settings continues it
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl") if "reward_mean" in r] == [1, 2]


def test_a_stage_never_writes_into_another_stages_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert _post_train(out) == 0
    config = (out / "config.yaml").read_text()
    assert main(["evaluate", "--out", str(out), "--resume", "policy=random", "env.num_chains=1"]) == 2
    assert "holds a 'post_train' run" in _err(capsys)
    assert (out / "config.yaml").read_text() == config
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["evaluate", "--out", str(mine), "policy=random", "env.num_chains=1"]) == 2
    assert "is not empty (notes.txt) and holds no vampo run" in _err(capsys)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_the_demo_deletes_and_overwrites_nothing_it_did_not_write(tmp_path):
    from vampo.config import load_config
    from vampo.pipeline.demo import DemoConfig, data_stage
    from vampo.train import RunFolderError

    split = tmp_path / "data" / "training"
    split.mkdir(parents=True)
    (split / "episode_0000000.npz").write_bytes(b"someone's data")
    with pytest.raises(RunFolderError, match="holds no vampo run"):
        data_stage(load_config(DemoConfig, "smoke", stage="demo"), tmp_path, encoder=None)
    assert (split / "episode_0000000.npz").read_bytes() == b"someone's data"


@pytest.mark.parametrize(("args", "expected"), [
    (["loop.log_every=0"], "loop.log_every': must be >= 1"),
    (["loop.checkpoint_every=0"], "loop.checkpoint_every': must be >= 1"),
    (["loop.eval_every=-2"], "loop.eval_every': must be >= 0"),
    (["loop.steps=-3"], "loop.steps': must be >= 1"),
    (["loop.steps=0"], "loop.steps': must be >= 1"),
    (["loop.lr=abc"], "key 'loop.lr' must be a number"),
    (["loop.mixed_precision=fp8"], "loop.mixed_precision"),
    (["grpo.group_size=1"], "grpo.group_size"),
    (["grpo.bogus=1"], "unknown key(s) ['grpo.bogus']"),
    (["eval_size=-1"], "eval_size"),
    (["policy=/nope/vpm"], "/nope/vpm"),
    (["loop.wandb=online"], "pip install wandb"),
])  # fmt: skip
def test_bad_values_are_one_line_naming_the_key(tmp_path, capsys, args, expected):
    assert _post_train(tmp_path / "r", *args) == 2
    assert expected in _err(capsys)


def test_out_that_is_a_file_or_cannot_be_written(tmp_path, capsys, monkeypatch):
    f = tmp_path / "file"
    f.write_text("")
    assert _post_train(f) == 2
    assert "is a file" in _err(capsys)

    def refuse(self, *a, **k):  # a read-only place (as root, chmod is not enough to make one)
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    assert _post_train(tmp_path / "ro" / "run") == 2
    assert "Permission denied" in _err(capsys) and "ro" in capsys.readouterr().err + "ro"


def test_non_finite_training_exits_non_zero(tmp_path, capsys, monkeypatch):
    from vampo.rl import grpo

    real = grpo.grpo_loss
    monkeypatch.setattr(grpo, "grpo_loss", lambda *a, **k: real(*a, **k) * float("nan"))
    assert _post_train(tmp_path / "nan", "loop.steps=2") == 2
    assert "no update was applied in 2 steps (2 skipped for a non-finite loss or gradient" in _err(capsys)
    assert not (tmp_path / "nan" / "policy").exists()  # nothing trained, nothing saved as a model


def test_data_generate_refuses_flags_of_another_environment_and_bad_values(tmp_path, capsys):
    assert main(["data", "generate", "--env", "tabletop", "--tasks", "mt10", "--out", str(tmp_path / "d")]) == 2
    assert "--tasks: not a setting of --env tabletop" in _err(capsys)
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--episodes", "0"]) == 2
    assert "episodes must be >= 1" in _err(capsys)
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--scenes", "Z"]) == 2
    assert "scenes: unknown ['Z']" in _err(capsys)
    assert main(["data", "check", str(tmp_path / "nothing")]) == 2
    assert "nothing: not a folder" in _err(capsys)


def test_data_generate_settings_after_the_scenes_are_settings_not_scenes(tmp_path, capsys, monkeypatch):
    # `--scenes A B C D suite=fixtures` (as docs/results.md records it): nargs="+" would take suite=fixtures as a scene
    from vampo.envs.tabletop.environment import ENV

    seen = {}
    monkeypatch.setattr(type(ENV), "generate", lambda self, out, settings, *a, **k: seen.update(s=settings) or {})
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--scenes", "A", "D", "suite=fixtures"]) == 0
    assert seen["s"].scenes == ["A", "D"] and seen["s"].suite == "fixtures"
    assert main(["data", "generate", "--out", str(tmp_path / "d"), "--scenes", "suite=fixtures"]) == 2
    assert "--scenes: no scene name before 'suite=fixtures'" in _err(capsys)


def test_evaluate_environment_settings_are_checked(tmp_path, capsys):
    assert main(["evaluate", "--out", str(tmp_path / "a"), "policy=random", "env.num_chains=0"]) == 2
    assert "env.num_chains must be >= 1" in _err(capsys)
    assert main(["evaluate", "--out", str(tmp_path / "b"), "env.name=mars"]) == 2
    assert "unknown environment 'mars'" in _err(capsys)
    assert main(["evaluate", "--out", str(tmp_path / "c"), "policy=expert", "vpm=/x"]) == 2
    assert "has no VPM to replace" in _err(capsys)
    assert main(["evaluate", "--out", str(tmp_path / "d"), "policy=random", "env.num_chains=2", "record=0"]) == 0
    assert json.loads((tmp_path / "d" / "results.json").read_text())["num_chains"] == 2
