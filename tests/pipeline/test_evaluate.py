import json

import pytest

from vampo.config import load_config
from vampo.pipeline.evaluate import EvaluateConfig, evaluate


@pytest.mark.parametrize("policy, low, high", [("expert", 4.5, 5.0), ("random", 0.0, 0.2)])
def test_reference_policies_through_vampo_evaluate(tmp_path, policy, low, high):
    cfg = load_config(EvaluateConfig, "smoke", [f"policy={policy}", "env.num_chains=12", "env.batch=6"],
                      stage="evaluate")  # fmt: skip
    res = evaluate(cfg, tmp_path, progress=False)
    assert low <= res["avg_len"] <= high
    assert res["avg_len"] == pytest.approx(sum(res["success_in_a_row"]))
    assert res["num_chains"] == 12
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["avg_len"] == res["avg_len"] and (tmp_path / "config.yaml").is_file()
    assert (tmp_path / "metrics.jsonl").is_file() and (tmp_path / "videos" / "chain_00.gif").is_file()


def test_missing_policy_folder_is_named(tmp_path):
    cfg = load_config(EvaluateConfig, None, ["policy=/nope/policy"])
    with pytest.raises(FileNotFoundError, match="/nope/policy"):
        evaluate(cfg, tmp_path, progress=False)


def test_fixture_suite_and_policy_options(tmp_path):
    """The fixture suite over mixed scenes; a learned policy re-planning every 3 steps on shuffled features."""
    cfg = load_config(EvaluateConfig, "smoke", ["policy=expert", "env.suite=fixtures", "env.scenes=[A,B,C,D]",
                                                "env.num_chains=8", "record=0"], stage="evaluate")  # fmt: skip
    res = evaluate(cfg, tmp_path / "expert", progress=False)
    assert res["avg_len"] >= 4.5 and set(res["per_task"]) <= {
        "open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
        "turn_on_led", "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb",
    }  # fmt: skip
    cfg = load_config(EvaluateConfig, "smoke", ["env.suite=fixtures", "env.num_chains=2", "env.batch=2",
                                                "env.max_steps=12", "execute=3", "shuffle_features=true", "record=0"],
                      stage="evaluate")  # fmt: skip
    res = evaluate(cfg, tmp_path / "shipped", progress=False)
    assert res["num_chains"] == 2
    with pytest.raises(ValueError, match="'execute' / 'shuffle_features' need a learned policy"):
        evaluate(load_config(EvaluateConfig, None, ["policy=expert", "execute=2"]), tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="env.suite"):
        evaluate(load_config(EvaluateConfig, None, ["env.suite=blocks"]), tmp_path / "y", progress=False)


def test_batches_in_worker_processes_match_one_process(tmp_path):
    """env.workers=2 forks one process per batch: with one thread each, the same chains, steps and videos as the
    batches run one after another in this process at one thread."""
    import torch

    from vampo.train import torch_threads

    args = ["policy=shipped:suite", "env.suite=fixtures", "env.scenes=[A,B]", "env.num_chains=4", "env.batch=2",
            "env.max_steps=20", "record=3"]  # fmt: skip
    with torch_threads(1):
        one = evaluate(load_config(EvaluateConfig, "smoke", args, stage="evaluate"), tmp_path / "one", progress=False)
    with torch_threads(2):
        two = evaluate(load_config(EvaluateConfig, "smoke", [*args, "env.workers=2"], stage="evaluate"),
                       tmp_path / "two", progress=False)  # fmt: skip
        assert torch.get_num_threads() == 2  # the workers' thread count stays in the workers
    assert two["chains"] == one["chains"] and two["avg_len"] == one["avg_len"]
    gifs = ["chain_00.gif", "chain_01.gif", "chain_02.gif"]  # record=3: both of batch 0, the first of batch 1
    assert sorted(p.name for p in (tmp_path / "two" / "videos").iterdir()) == gifs
    for name in gifs:  # the frames follow every action: the same trajectories, not only the same outcome
        assert (tmp_path / "two" / "videos" / name).read_bytes() == (tmp_path / "one" / "videos" / name).read_bytes()
    with pytest.raises(ValueError, match="env.workers must be >= 0"):
        evaluate(load_config(EvaluateConfig, None, ["policy=expert", "env.workers=-1"]), tmp_path / "x", progress=False)


def test_a_chains_result_does_not_depend_on_its_batch(tmp_path):
    """Per-chain noise: the same chains, steps and videos whether 4 chains run as one batch or as two of 2."""
    from vampo.train import torch_threads

    args = ["policy=shipped:suite", "env.suite=fixtures", "env.scenes=[A,B]", "env.num_chains=4", "env.max_steps=20",
            "record=4"]  # fmt: skip
    with torch_threads(1):
        runs = {b: evaluate(load_config(EvaluateConfig, "smoke", [*args, f"env.batch={b}"], stage="evaluate"),
                            tmp_path / str(b), progress=False) for b in (2, 4)}  # fmt: skip
    assert runs[2]["chains"] == runs[4]["chains"]
    for i in range(4):
        name = f"chain_{i:02d}.gif"
        assert (tmp_path / "2" / "videos" / name).read_bytes() == (tmp_path / "4" / "videos" / name).read_bytes()


def test_holding_spent_chunks_leaves_the_policys_chains_unchanged(tmp_path):
    """env.hold (the chains whose chunk ran out wait for the batch's others): the same chains as re-planning at once."""
    from vampo.train import torch_threads

    args = ["policy=shipped:suite", "env.suite=fixtures", "env.scenes=[A,B,C,D]", "env.num_chains=4",
            "env.max_steps=40", "env.batch=4", "record=0"]  # fmt: skip
    with torch_threads(1):
        runs = {h: evaluate(load_config(EvaluateConfig, "smoke", [*args, f"env.hold={h}"], stage="evaluate"),
                            tmp_path / str(h), progress=False) for h in ("false", "true")}  # fmt: skip
    assert runs["true"]["chains"] == runs["false"]["chains"]
    # a subtask ended before its chain's chunk did, so that chain waited for the others: holding was exercised
    assert any(0 < sum(c["steps"][: c["completed"]]) % 10 for c in runs["true"]["chains"])
