from dataclasses import dataclass

import yaml

from vampo.runlog import RunLog, read_metrics


@dataclass
class C:
    lr: float = 0.1


def test_runlog_writes_config_and_metrics_and_truncates_on_resume(tmp_path):
    log = RunLog(tmp_path / "run", C())
    for step in range(5):
        log.log(step, loss=float(step), nan=float("nan"))
    log.close()
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text()) == {"lr": 0.1}
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [r["step"] for r in rows] == [0, 1, 2, 3, 4] and rows[0]["nan"] == "nan"
    log.truncate_after(2)
    assert [r["step"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl")] == [0, 1, 2]


def test_disabled_runlog_writes_nothing(tmp_path):
    log = RunLog(tmp_path / "r", C(), enabled=False)
    log.log(0, loss=1.0)
    assert not (tmp_path / "r").exists()
