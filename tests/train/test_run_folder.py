"""Run folders: config and metrics, and the rules — new or own with --resume, no changed settings, one process."""

from dataclasses import dataclass, field

import pytest
import yaml

from vampo.train import RunFolder, RunFolderError, read_metrics, read_run, stage_status


@dataclass
class Loop:
    lr: float = 0.1
    steps: int = 10
    log_every: int = 5


@dataclass
class C:
    data: str = "x"
    loop: Loop = field(default_factory=Loop)


EXEMPT = ("loop.steps", "log_every")


def test_writes_config_run_record_and_metrics_and_truncates_on_resume(tmp_path):
    with RunFolder(tmp_path / "run", "s", C()) as log:
        for step in range(5):
            log.log(step, loss=float(step), nan=float("nan"))
        log.truncate_after(2)
        log.finish()
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["loop"]["lr"] == 0.1
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [r["step"] for r in rows] == [0, 1, 2] and rows[0]["nan"] == "nan"
    run = read_run(tmp_path / "run")
    assert run["stage"] == "s" and run["finished"] and len(run["config_sha256"]) == 64


def test_a_non_main_rank_writes_nothing(tmp_path):
    log = RunFolder(tmp_path / "r", "s", C(), main=False)
    log.log(0, loss=1.0)
    log.finish()
    assert not (tmp_path / "r").exists()


def test_only_new_folders_or_the_same_stage_with_resume(tmp_path):
    out = tmp_path / "run"
    RunFolder(out, "s", C()).close()
    with pytest.raises(RunFolderError, match="pass --resume"):
        RunFolder(out, "s", C())
    with pytest.raises(RunFolderError, match="holds a 's' run"):
        RunFolder(out, "other", C(), resume=True)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "mine.txt").write_text("user data")
    with pytest.raises(RunFolderError, match="not empty .*mine.txt"):
        RunFolder(tmp_path / "data", "s", C())
    assert (tmp_path / "data" / "mine.txt").read_text() == "user data"
    (tmp_path / "file").write_text("")
    with pytest.raises(RunFolderError, match="is a file"):
        RunFolder(tmp_path / "file", "s", C())


def test_resume_refuses_changed_settings_naming_them_but_allows_bookkeeping(tmp_path):
    out = tmp_path / "run"
    RunFolder(out, "s", C(), exempt=EXEMPT).close()
    with pytest.raises(RunFolderError, match=r"loop.lr: 0.1 → 0.2"):
        RunFolder(out, "s", C(loop=Loop(lr=0.2)), resume=True, exempt=EXEMPT)
    with RunFolder(out, "s", C(loop=Loop(steps=20, log_every=1)), resume=True, exempt=EXEMPT) as r:
        assert r.resumed
    assert yaml.safe_load((out / "config.yaml").read_text())["loop"]["steps"] == 20  # the resolved config follows


def test_two_processes_never_share_a_folder(tmp_path):
    out = tmp_path / "run"
    first = RunFolder(out, "s", C())
    with pytest.raises(RunFolderError, match="in use by another process"):
        RunFolder(out, "s", C(), resume=True)
    first.close()
    RunFolder(out, "s", C(), resume=True).close()  # released


def test_stage_status_of_sub_stage_folders(tmp_path):
    out = tmp_path / "stage"
    assert stage_status(out, "s", C()) == "new"
    with RunFolder(out, "s", C()) as r:
        assert stage_status(out, "s", C()) == "partial"
        r.finish()
    assert stage_status(out, "s", C()) == "finished"
    with pytest.raises(RunFolderError, match="other settings .*data: 'x' → 'y'"):
        stage_status(out, "s", C(data="y"))
    with pytest.raises(RunFolderError, match="holds a 's' run"):
        stage_status(out, "t", C())


def test_a_new_run_that_fails_before_writing_leaves_no_trace(tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "wandb", None)  # W&B absent (None in sys.modules fails import)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        with RunFolder(out, "s", C()):
            raise RuntimeError("the stage failed while loading its inputs")
    assert not out.exists()
    with pytest.raises(ImportError, match="pip install wandb"):  # W&B asked for but absent: nothing stays behind
        RunFolder(tmp_path / "w", "s", C(), wandb="offline")
    assert not (tmp_path / "w").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RuntimeError):
        with RunFolder(empty, "s", C()):
            raise RuntimeError("boom")
    assert empty.is_dir() and list(empty.iterdir()) == []  # the user's empty folder stays, and stays empty
    with RunFolder(out, "s", C()) as r:  # once it logged, a failed run is kept for --resume
        r.log(1, loss=1.0)
    assert (out / "metrics.jsonl").is_file()


def test_wandb_gets_the_config_the_scalars_and_a_stable_run_id(tmp_path, monkeypatch):
    """loop.wandb=offline with W&B installed (a stand-in module here): init once per run id, scalars per step."""
    import sys
    import types

    calls = []

    class Run:
        def log(self, data, step):
            calls.append(("log", step, data))

        def finish(self):
            calls.append(("finish",))

    fake = types.SimpleNamespace(util=types.SimpleNamespace(generate_id=lambda: "abc123"),
                                 init=lambda **kw: calls.append(("init", kw)) or Run())  # fmt: skip
    monkeypatch.setitem(sys.modules, "wandb", fake)
    with RunFolder(tmp_path / "run", "s", C(), wandb="offline") as r:
        r.log(3, loss=0.5, note="text")
    init = calls[0][1]
    assert init["mode"] == "offline" and init["id"] == "abc123" and init["config"]["loop"]["lr"] == 0.1
    assert ("log", 3, {"loss": 0.5}) in calls and calls[-1] == ("finish",)
    assert read_run(tmp_path / "run")["wandb_id"] == "abc123"  # a resume continues the same W&B run


def test_a_setting_added_since_the_run_resumes_at_its_default(tmp_path):
    """A folder written before a setting existed resumes when the setting keeps its default, not otherwise."""
    out = tmp_path / "run"
    RunFolder(out, "s", C(data="y")).close()
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    del cfg["loop"]["lr"]  # as written by a version without loop.lr
    (out / "config.yaml").write_text(yaml.safe_dump(cfg))
    RunFolder(out, "s", C(data="y"), resume=True).close()  # lr at its default: the old run ran as it does now
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    del cfg["loop"]["lr"]
    (out / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(RunFolderError, match=r"loop.lr: '<absent>' → 0.5"):
        RunFolder(out, "s", C(data="y", loop=Loop(lr=0.5)), resume=True)
    with pytest.raises(RunFolderError, match=r"data: 'y' → 'z'"):  # a stored key still counts as before
        RunFolder(out, "s", C(data="z"), resume=True)
