"""`vampo demo` / `vampo ablate` end to end on their smoke presets (the shipped policy, toy-sized stages)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vampo.config import load_config
from vampo.eval.video import latent_metrics
from vampo.pipeline.demo import DemoConfig, demo
from vampo.pipeline.report import CONTROL, ROWS
from vampo.train import RunFolderError


def test_full_preset_is_the_demo_suite_and_benchmark_the_whole_benchmark():
    """`--preset full` post-trains and evaluates on the suite's scenes with the suite head; `benchmark` keeps ABC→D."""
    from vampo.pipeline.demo import check_config

    full = load_config(DemoConfig, "full", stage="demo")
    check_config(full)
    assert full.base == "shipped:suite" and full.evaluate.env.suite == full.train_data.suite == "fixtures"
    assert set(full.evaluate.env.scenes) <= set(full.train_data.scenes)  # D→D-like: the scenes it was trained on
    assert full.evaluate.env.num_chains >= 200  # the chains per row
    assert full.train_data.seed not in (3, 5)  # not the head's own training (seed 3) or validation (5) chains
    bench = load_config(DemoConfig, "benchmark", stage="demo")
    check_config(bench)
    assert bench.base == "shipped" and bench.evaluate.env.suite == "all" and bench.evaluate.env.scenes == ["D"]
    # Both shipped heads were trained on windows starting at every frame (pad_end); a retrain on windows that stop
    # (F − 1)·s frames before each subtask's end never sees how a subtask ends, and unlearns it (docs/results.md).
    assert full.encode.pad_end and bench.encode.pad_end


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    report = demo(load_config(DemoConfig, "smoke", stage="demo"), out)
    return out, report


def test_demo_smoke_report(smoke_run):
    out, report = smoke_run
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["rows"] == report["rows"]
    names = [*ROWS, CONTROL]  # the smoke preset runs the retrain control too
    assert [r["name"] for r in report["rows"]] == names
    for r in report["rows"]:
        sr = r["success_in_a_row"]
        assert len(sr) == 2 and all(a >= b for a, b in zip(sr, sr[1:], strict=False))
        assert r["avg_len"] == pytest.approx(sum(sr))  # Avg Len is the sum of the success-in-a-row fractions
        assert r["latent_l1"] > 0 and -1 <= r["latent_cos"] <= 1
        assert 1 <= r["avg_er"] and 0 < r["avg_err"] <= 1
    base, post_vpm, post_both, control = report["rows"]
    assert post_vpm["latent_l1"] == post_both["latent_l1"]  # the same post-trained VPM
    assert control["latent_l1"] == base["latent_l1"] and control["agm"] == "retrained on base features"
    assert base["avg_er"] != post_both["avg_er"]  # the retrained AGM is another function of v
    assert base["avg_er"] != control["avg_er"]  # the control's AGM was retrained too
    assert set(report["avg_len_change"]) == set(names[1:])
    paired = report["change_over_control"]  # post_vpm_post_agm − post_agm over the same chains
    ctl, both = (r["avg_len"] for r in (control, post_both))
    assert paired["mean_diff"] == pytest.approx(both - ctl, abs=1e-9)
    for rel in report["files"].values():
        assert (out / rel).is_file(), rel
    md = (out / "report.md").read_text()
    assert "| `post_vpm_post_agm` |" in md and "| `post_agm` |" in md and "success_in_a_row.png" in md
    assert "- `post_vpm_post_agm` − `post_agm` Avg Len (what post-training adds" in md
    assert "| copy the first frame (no model) |" in md and "Protocol: " in md
    lc = report["long_chains"]  # the same rows on longer chains (L-CALVIN in the full preset)
    assert lc["chain_len"] == 3 and [r["name"] for r in lc["rows"]] == names
    assert all(len(r["success_in_a_row"]) == 3 for r in lc["rows"]) and set(lc["avg_len_change"]) == set(names[1:])
    assert "change_over_control" in lc
    assert "## Chains of 3 (L-CALVIN)" in md
    # The post-trained VPM folder is complete (UNet + VAE), so `vampo evaluate vpm=` takes it as is.
    assert (out / "post_train" / "policy" / "vae" / "config.json").is_file()


def test_demo_rerun_skips_finished_stages(smoke_run):
    out, report = smoke_run
    done = [out / "post_train" / "summary.json", out / "agm" / "policy" / "vampo_policy.json", out / "er" / "er.json",
            out / "agm_control" / "policy" / "vampo_policy.json"]  # fmt: skip
    done += sorted((out / "eval").glob("*/results.json"))
    stamps = {p: p.stat().st_mtime_ns for p in done}
    again = demo(load_config(DemoConfig, "smoke", stage="demo"), out)
    assert again["rows"] == report["rows"] and again["resumed"]
    assert {p: p.stat().st_mtime_ns for p in done} == stamps  # no finished stage ran again


def test_demo_rerun_with_changed_settings_is_refused_naming_the_key(smoke_run):
    out, _ = smoke_run
    with pytest.raises(RunFolderError, match=r"post_train.loop.lr: 0.0001 → 0.001"):
        demo(load_config(DemoConfig, "smoke", ["post_train.loop.lr=1e-3"], stage="demo"), out)
    # bookkeeping keys (what is logged, how fast) may change
    demo(load_config(DemoConfig, "smoke", ["post_train.loop.progress=true"], stage="demo"), out)


def test_ablate_smoke_in_its_own_folder(smoke_run, tmp_path):
    from vampo.pipeline.ablate import AblateConfig, ablate

    _, report = smoke_run
    out = tmp_path / "ablate"
    table = ablate(load_config(AblateConfig, "smoke", ["variants={ddpo: [grpo.algo=ddpo]}"], stage="ablate"), out)
    names = [r["name"] for r in table["rows"]]
    assert names == ["base", "ddpo"]
    assert table["rows"][0]["avg_len"] == report["rows"][0]["avg_len"]  # the same data, base and evaluation
    ddpo = table["rows"][1]
    assert ddpo["overrides"] == ["grpo.algo=ddpo"] and ddpo["iterations"] == 2
    assert "latent_l1_change" in ddpo and (out / "ablation.md").is_file()
    cfg = json.loads((out / "variants" / "ddpo" / "post_train" / "summary.json").read_text())
    assert cfg["iterations"] == 2


def test_ablate_rejects_an_unknown_override_key(tmp_path):
    from vampo.config import ConfigError
    from vampo.pipeline.ablate import AblateConfig, ablate

    cfg = load_config(AblateConfig, "smoke", ["variants={bad: [grpo.nope=1]}"], stage="ablate")
    with pytest.raises(ConfigError, match=r"variants\.bad.*grpo\.nope"):
        ablate(cfg, tmp_path / "a")
    assert not (tmp_path / "a").exists()  # refused before anything was written


def test_latent_metrics_of_copying_equal_the_baseline():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 4, 2, 3, 3, generator=g)
    copy = x0[:, :1].expand_as(x0).clone()
    m = latent_metrics({"copy": copy, "exact": x0.clone()}, x0)
    assert m["copy"]["l1"] == pytest.approx(m["copy_first_frame"]["l1"])
    assert m["exact"]["l1"] == 0 and m["exact"]["cos"] == pytest.approx(1.0)
    want = (copy[:, 1:] - x0[:, 1:]).abs().flatten(1).mean(1).numpy()
    np.testing.assert_allclose(m["copy"]["l1_per_sample"], want, rtol=1e-6)
