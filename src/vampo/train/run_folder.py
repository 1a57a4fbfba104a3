"""Run folders: what a stage may write where, and the logs it writes there.

    OUT/run.json       stage, a hash of the resolved config, started / finished
    OUT/config.yaml    the resolved config (what a resume or a demo re-run is compared with, key by key)
    OUT/metrics.jsonl  one JSON object per logged step (TensorBoard in OUT/tb/, and W&B when enabled)
    OUT/.lock          held (flock, exclusive) while a process works in the folder

The rules (docs/design.md §11): a stage writes only into a folder that is new (absent or empty) or that holds a
run of the same stage and is resumed (`--resume`); a resume under a changed config is refused, naming the keys
that changed (bookkeeping keys such as `loop.log_every` excepted); two processes never work in one folder.
Only the main process (rank 0) checks and writes; other ranks get a RunFolder whose writes are no-ops.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from vampo.config import config_to_dict

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
LOCK_FILE = ".lock"
_SCAFFOLD = {LOCK_FILE, CONFIG_FILE}  # what a run that died before writing run.json can have left
_OWN = {LOCK_FILE, CONFIG_FILE, RUN_FILE, RUN_FILE + ".tmp"}  # what opening a new run folder writes


class RunFolderError(ValueError):
    """A run folder cannot be used as asked; the message names the folder and what to do."""


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if d else {prefix[:-1]: {}}
    return {prefix[:-1]: d}


def _exempt(key: str, exempt: Iterable[str]) -> bool:
    """`key` matches an exempt entry: the same dotted path, or (for a bare name) that name as the last part."""
    return any(key == e or key.endswith("." + e) or ("." not in e and key.split(".")[-1] == e) for e in exempt)


def config_hash(cfg: Any, exempt: Iterable[str] = ()) -> str:
    """sha256 of the resolved config without the exempt keys (a fingerprint; comparisons use the configs)."""
    flat = {k: v for k, v in _flatten(config_to_dict(cfg)).items() if not _exempt(k, exempt)}
    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()


def config_changes(old: dict[str, Any], new: dict[str, Any], exempt: Iterable[str] = (),
                   defaults: dict[str, Any] | None = None) -> list[str]:  # fmt: skip
    """'key: old → new' for every leaf that differs between two resolved configs (exempt keys ignored).

    A key the old config lacks is unchanged when the new value is its `defaults` value: a run folder written
    before a setting existed ran with what that setting's default does now.
    """
    a, b, d = _flatten(old), _flatten(new), _flatten(defaults or {})
    keys = sorted(
        k
        for k in set(a) | set(b)
        if not _exempt(k, exempt)
        and a.get(k, "<absent>") != b.get(k, "<absent>")
        and not (k not in a and k in d and b.get(k) == d[k])
    )
    return [f"{k}: {a.get(k, '<absent>')!r} → {b.get(k, '<absent>')!r}" for k in keys]


def _defaults_like(cfg: Any) -> dict[str, Any] | None:
    """The class defaults of every leaf of `cfg`, nested as `cfg` (each nested config of its own class); None when a
    class cannot be built without arguments."""
    try:
        blank = type(cfg)()
    except TypeError:
        return None
    plain, out = config_to_dict(blank), {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            sub = _defaults_like(v)
            if sub is not None:
                out[f.name] = sub
        else:
            out[f.name] = plain[f.name]
    return out


def _jsonable(v: Any) -> Any:
    if hasattr(v, "item") and callable(v.item):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # JSON has no NaN/inf; keep them visible as strings
    return v


def read_run(out: str | Path) -> dict[str, Any] | None:
    """OUT/run.json, or None when the folder holds no vampo run."""
    path = Path(out) / RUN_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{path}: not valid JSON ({e}); this folder's run record is damaged") from e
    if not isinstance(data, dict) or "stage" not in data:
        raise RunFolderError(f"{path}: not a vampo run record (no 'stage')")
    return data


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """All rows of a metrics.jsonl (a torn last line from a killed run is skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _contents(out: Path) -> set[str]:
    return {p.name for p in out.iterdir()} if out.is_dir() else set()


def stage_status(out: str | Path, stage: str, cfg: Any, exempt: Iterable[str] = ()) -> str:
    """ "new", "partial" or "finished" for a sub-stage folder the caller would run `cfg` in; a folder that holds
    another stage, or this stage under another config, raises naming the keys that differ."""
    out = Path(out)
    run = read_run(out)
    if run is None:
        if _contents(out) - _SCAFFOLD:
            raise RunFolderError(f"{out} is not empty and holds no vampo run (no {RUN_FILE}); pick a new folder")
        return "new"
    if run["stage"] != stage:
        raise RunFolderError(f"{out} holds a {run['stage']!r} run, not {stage!r}; pick a new folder")
    changes = _changes_against(out, cfg, exempt)
    if changes:
        raise RunFolderError(f"{out} holds a {stage!r} run with other settings ({'; '.join(changes[:8])}"
                             f"{' …' if len(changes) > 8 else ''}); use a new --out to run these")  # fmt: skip
    return "finished" if run.get("finished") else "partial"


def _changes_against(out: Path, cfg: Any, exempt: Iterable[str]) -> list[str]:
    """What differs between the run's stored resolved config and `cfg` (the stored config is the authority)."""
    path = out / CONFIG_FILE
    try:
        old = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        old = None
    if not isinstance(old, dict):
        return [f"{path} is missing or unreadable"]

    # Compare what a YAML round trip of the new config gives, so tuples, floats and None compare as stored.
    def roundtrip(d: Any) -> Any:
        return yaml.safe_load(yaml.safe_dump(d))

    defaults = _defaults_like(cfg)
    return config_changes(old, roundtrip(config_to_dict(cfg)), exempt, roundtrip(defaults) if defaults else None)


class RunFolder:
    """A stage's run folder, checked, locked and opened for logging; use as a context manager (or `close()`)."""

    def __init__(self, out: str | Path, stage: str, cfg: Any, *, resume: bool = False, main: bool = True,
                 tensorboard: bool = False, wandb: str = "off", exempt: Iterable[str] = ()):  # fmt: skip
        self.out, self.stage, self.enabled = Path(out), stage, main
        self.exempt = tuple(exempt)
        self.metrics_path = self.out / METRICS_FILE
        self.resumed = False
        self._tb = self._wandb = self._lock_fd = None
        self._created = self._lock_created = False
        if not main:
            return
        if self.out.exists() and not self.out.is_dir():
            raise RunFolderError(f"--out {self.out} is a file, not a folder")
        self._created = not self.out.exists()
        if not self._created:
            self._check(cfg, resume)  # before the lock file: a refused folder is left exactly as it was
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            self._check_and_record(cfg, resume)
            if tensorboard:
                self._open_tensorboard()
            if wandb != "off":
                self._open_wandb(cfg, wandb)
        except BaseException:
            if not self.resumed:
                self._discard_if_empty()
            self.close()
            raise

    # ---- the rules -----------------------------------------------------------------------------------------------

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # no flock on this platform: run unlocked
            return
        self._lock_created = not (self.out / LOCK_FILE).exists()
        fd = os.open(self.out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunFolderError(f"{self.out} is in use by another process (it holds {self.out / LOCK_FILE}); "
                                 "wait for it or pick another --out") from None  # fmt: skip
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def _check(self, cfg: Any, resume: bool) -> dict[str, Any] | None:
        """The rules, checked without writing anything; returns the stored run record (None for a new folder)."""
        run = read_run(self.out)
        if run is None:
            stray = _contents(self.out) - _SCAFFOLD
            if stray:
                listed = ", ".join(sorted(stray)[:5])
                raise RunFolderError(f"{self.out} is not empty ({listed}) and holds no vampo run; pick a new --out "
                                     "(vampo never writes into a folder it did not create)")  # fmt: skip
            return None
        if run["stage"] != self.stage:
            raise RunFolderError(f"{self.out} holds a {run['stage']!r} run; the {self.stage!r} stage will not write "
                                 "into it — pick a new --out")  # fmt: skip
        if not resume:
            state = "a finished" if run.get("finished") else "an unfinished"
            raise RunFolderError(f"{self.out} already holds {state} {self.stage!r} run; pass --resume to continue "
                                 "it, or pick a new --out")  # fmt: skip
        changes = _changes_against(self.out, cfg, self.exempt)
        if changes:
            more = " …" if len(changes) > 8 else ""
            raise RunFolderError(f"--resume of {self.out} with changed settings ({'; '.join(changes[:8])}{more}); "
                                 "resume with the run's own settings or start a new --out")  # fmt: skip
        return run

    def _check_and_record(self, cfg: Any, resume: bool) -> None:
        run = self._check(cfg, resume)  # again, under the lock
        digest = config_hash(cfg)
        if run is None:
            if resume:
                log.warning("--resume given but %s holds no run yet; starting it", self.out)
            run = {"stage": self.stage, "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "resumes": 0}
        else:
            self.resumed = True
            run["resumes"] = int(run.get("resumes", 0)) + 1
        run.update(config_sha256=digest, finished=None)
        (self.out / CONFIG_FILE).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
        self._write_run(run)

    def _write_run(self, run: dict[str, Any]) -> None:
        tmp = self.out / (RUN_FILE + ".tmp")
        tmp.write_text(json.dumps(run, indent=1) + "\n")
        tmp.replace(self.out / RUN_FILE)
        self._run = run

    def finish(self, **info: Any) -> None:
        """Mark the run finished (a later `--resume` or demo re-run may then reuse its result)."""
        if self.enabled:
            self._write_run({**self._run, **info, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})

    # ---- logging -------------------------------------------------------------------------------------------------

    def _open_tensorboard(self) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional at run time
            log.warning("tensorboard is not installed; logging to %s only", METRICS_FILE)
            return
        self._tb = SummaryWriter(str(self.out / "tb"))

    def _open_wandb(self, cfg: Any, mode: str) -> None:
        try:
            import wandb
        except ImportError as e:
            raise ImportError(
                f"loop.wandb={mode!r} needs Weights & Biases: pip install wandb (or loop.wandb=off)"
            ) from e
        run_id = self._run.get("wandb_id") or wandb.util.generate_id()
        if self._run.get("wandb_id") != run_id:
            self._write_run({**self._run, "wandb_id": run_id})
        self._wandb = wandb.init(project=os.environ.get("WANDB_PROJECT", "vampo"), name=f"{self.stage}-{self.out.name}",
                                 id=run_id, resume="allow", dir=str(self.out), mode=mode,
                                 config=config_to_dict(cfg))  # fmt: skip

    def truncate_after(self, step: int) -> None:
        """On resume, drop metric rows past the checkpointed step, so that the log matches the run."""
        if not self.enabled or not self.metrics_path.exists():
            return
        keep = [json.dumps(r) for r in read_metrics(self.metrics_path) if r.get("step", -1) <= step]
        self.metrics_path.write_text("".join(k + "\n" for k in keep))

    def log(self, step: int, **metrics: Any) -> None:
        """Append one row {step, time, **metrics} to metrics.jsonl (and the scalar ones to TensorBoard / W&B)."""
        if not self.enabled:
            return
        row = {"step": step, "time": round(time.time(), 3), **{k: _jsonable(v) for k, v in metrics.items()}}
        with self.metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        scalars = {k: v for k, v in row.items() if k not in ("step", "time") and isinstance(v, int | float)
                   and not isinstance(v, bool)}  # fmt: skip
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log(scalars, step=step)

    def close(self) -> None:
        """Flush the loggers and release the lock (idempotent)."""
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is not None and self.enabled and not self.resumed:
            self._discard_if_empty()
        self.close()

    def _discard_if_empty(self) -> None:
        """A new run that failed before writing anything of its own leaves no trace (so that a fixed command can
        be rerun without --resume); anything else in the folder stays."""
        if not self.out.is_dir() or _contents(self.out) - _OWN:
            return
        for name in _OWN - {LOCK_FILE}:
            (self.out / name).unlink(missing_ok=True)
        if self._lock_created:
            (self.out / LOCK_FILE).unlink(missing_ok=True)
        if self._created:
            try:
                self.out.rmdir()
            except OSError:
                pass
