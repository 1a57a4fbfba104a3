"""`vampo train-agm`: L_action on first-step features of a frozen VPM; policy folder; exact resume."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file
from tiny_stage import vpm_and_cache

from vampo.models import VideoActionPolicy
from vampo.models.presets import TINY_POLICY
from vampo.pipeline.train_agm import TrainAGMConfig, train_agm
from vampo.train import LoopConfig, latest_checkpoint, read_metrics


def test_train_agm_and_resume(tmp_path):
    vpm = vpm_and_cache(tmp_path, 8)
    frozen = {k: v.clone() for k, v in vpm.unet.state_dict().items()}

    def cfg(steps):
        loop = LoopConfig(
            steps=steps, batch_size=2, log_every=1, checkpoint_every=1, device="cpu", tensorboard=False, threads=1
        )
        return TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, loop=loop)

    m = train_agm(cfg(2), tmp_path / "a")
    assert "heldout_action_mse" in m and [r["step"] for r in read_metrics(tmp_path / "a" / "metrics.jsonl")] == [1, 2]
    policy = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy", expected=TINY_POLICY)
    assert all(torch.equal(frozen[k], v) for k, v in policy.vpm.unet.state_dict().items())  # the VPM stayed frozen
    train_agm(cfg(1), tmp_path / "b")
    train_agm(cfg(2), tmp_path / "b", resume=True)
    wa = load_file(str(latest_checkpoint(tmp_path / "a") / "model.safetensors"))
    wb = load_file(str(latest_checkpoint(tmp_path / "b") / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not any(k.startswith("vpm") for k in wa)
    # without --resume a folder holding a run is refused before the VPM is even loaded (feature
    # extraction takes minutes at scale): the missing vpm folder would fail later with another message
    with pytest.raises(ValueError, match="already holds a finished 'train_agm' run; pass --resume"):
        train_agm(replace(cfg(2), vpm=str(tmp_path / "missing")), tmp_path / "b")


def test_ema_policy_is_what_the_stage_saves(tmp_path):
    vpm_and_cache(tmp_path, 8)
    loop = LoopConfig(steps=3, batch_size=2, log_every=1, checkpoint_every=10, device="cpu", tensorboard=False,
                      threads=1, lr=1e-2, ema_decay=0.5)  # fmt: skip
    train_agm(
        TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, loop=loop), tmp_path / "a"
    )
    ema = load_file(str(latest_checkpoint(tmp_path / "a") / "ema.safetensors"))
    live = load_file(str(latest_checkpoint(tmp_path / "a") / "model.safetensors"))
    policy = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy", expected=TINY_POLICY)
    saved = {f"{m}.{k}": v for m in ("video_former", "agm") for k, v in getattr(policy, m).named_parameters()}
    assert saved.keys() == ema.keys()
    assert all(torch.equal(saved[k], ema[k]) for k in ema)  # the saved heads are the EMA ...
    assert any(not torch.equal(live[k], ema[k]) for k in ema)  # ... not the live weights


def test_feature_cache_matches_the_vpm_and_init_copies_the_heads(tmp_path):
    from vampo.data.latents import LatentDataset
    from vampo.pipeline.train_agm import _inputs, extract_features

    vpm = vpm_and_cache(tmp_path, 6)
    ds = LatentDataset(tmp_path / "c")
    policy = VideoActionPolicy(vpm, TINY_POLICY)
    cache = extract_features(policy, ds, list(range(5)), batch_size=3, seed=7, progress=False)
    assert cache.tokens.shape[0] == cache.goal.shape[0] == cache.actions.shape[0] == 5
    assert cache.tokens.dtype == torch.float16
    # Batch 2 of the cache (windows 3, 4) is the VPM's first step with generator seed (7, start index 3).
    first, tokens, goal, actions, proprio = _inputs(policy, [ds[3], ds[4]], torch.device("cpu"))
    want = policy.features(first, tokens, torch.Generator().manual_seed(7 * 1_000_003 + 3))
    torch.testing.assert_close(cache.tokens[3:].float(), want, rtol=1e-2, atol=1e-3)
    torch.testing.assert_close(cache.actions[3:], actions)
    torch.testing.assert_close(cache.proprio[3:], proprio)  # robot_obs of the same windows
    # feature_dtype bf16: the VPM's first step under bfloat16 autocast, as `vampo evaluate feature_dtype=bf16` acts
    half = extract_features(policy, ds, list(range(5)), batch_size=3, seed=7, progress=False, autocast=torch.bfloat16)
    want16 = policy.features(first, tokens, torch.Generator().manual_seed(7 * 1_000_003 + 3), torch.bfloat16)
    torch.testing.assert_close(half.tokens[3:].float(), want16, rtol=1e-2, atol=1e-3)
    assert not torch.equal(half.tokens, cache.tokens)  # it is another dtype's arithmetic, not the fp32 features

    loop = dict(batch_size=2, log_every=1, checkpoint_every=1, device="cpu", tensorboard=False, threads=1)
    base = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2,
                          loop=LoopConfig(steps=2, **loop))  # fmt: skip
    train_agm(base, tmp_path / "a", progress=False)
    fresh = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy").agm.net
    robot = torch.stack([ds[j]["robot_obs"].double() for j in range(4)])  # the 4 training windows (2 held out)
    torch.testing.assert_close(fresh.proprio_mean, robot.mean(0).float())  # a fresh head standardises by its data
    strided = replace(base, window_stride=2, loop=LoopConfig(steps=1, **loop))
    train_agm(strided, tmp_path / "s", progress=False)  # trains on windows 0 and 2 of the 4
    fresh2 = VideoActionPolicy.from_pretrained(tmp_path / "s" / "policy").agm.net
    torch.testing.assert_close(fresh2.proprio_mean, robot[[0, 2]].mean(0).float())
    with pytest.raises(ValueError, match="window_stride"):
        train_agm(replace(base, window_stride=0), tmp_path / "z", progress=False)
    with pytest.raises(ValueError, match="'feature_dtype' must be one of \\['fp32', 'bf16'\\], got 'fp16'"):
        train_agm(replace(base, feature_dtype="fp16"), tmp_path / "z", progress=False)
    train_agm(replace(base, feature_dtype="bf16", loop=LoopConfig(steps=1, **loop)), tmp_path / "h", progress=False)
    # lr 1e-30: the run's heads are those it started from (up to 1e-30 steps).
    again = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, max_windows=3,
                           init=str(tmp_path / "a" / "policy"), binarize_gripper=False,
                           loop=LoopConfig(steps=1, lr=1e-30, **loop))  # fmt: skip
    train_agm(again, tmp_path / "b", progress=False)
    pa = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy")
    pb = VideoActionPolicy.from_pretrained(tmp_path / "b" / "policy")
    sa, sb = pa.agm.state_dict(), pb.agm.state_dict()
    assert all(torch.allclose(sa[k], sb[k], rtol=0, atol=1e-20) for k in sa)
    assert pa.cfg.binarize_gripper and not pb.cfg.binarize_gripper  # an override still applies to init's config
    # Without the cache the VPM runs every step; the stage still trains.
    nocache = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, feature_cache=False,
                             binarize_gripper=False, loop=LoopConfig(steps=1, **loop))  # fmt: skip
    assert "loss" in train_agm(nocache, tmp_path / "n", progress=False)
    continuous = VideoActionPolicy.from_pretrained(tmp_path / "n" / "policy")
    assert pa.cfg.binarize_gripper and not continuous.cfg.binarize_gripper


def test_pooled_preset_trains_a_pooled_policy(tmp_path):
    """`--preset pooled` (policy tiny_pooled): the saved policy reads 4 × 4-pooled feature maps."""
    from vampo.config import load_config
    from vampo.models.presets import TINY_POOLED_POLICY
    from vampo.pipeline.train_agm import STAGE

    preset = load_config(TrainAGMConfig, "pooled", stage=STAGE)
    assert preset.policy == "tiny_pooled" and preset.loop.steps * preset.loop.batch_size == 1_024_000
    vpm_and_cache(tmp_path, 4)
    loop = replace(preset.loop, steps=1, batch_size=2, device="cpu", tensorboard=False, threads=1)
    cfg = replace(preset, vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, loop=loop)
    train_agm(cfg, tmp_path / "a")
    policy = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy", expected=TINY_POOLED_POLICY)
    assert policy.cfg.feature_pool == 4 and policy.video_former.cfg.num_tokens == 32
    # Fine-tuning from it (the demo's AGM retrain from the shipped policy) keeps its architecture; a preset
    # named beside `init` must be init's own.
    tune = replace(cfg, policy=None, init=str(tmp_path / "a" / "policy"), loop=replace(loop, lr=1e-30))
    train_agm(tune, tmp_path / "b")
    tuned = VideoActionPolicy.from_pretrained(tmp_path / "b" / "policy", expected=TINY_POOLED_POLICY)
    sa, sb = policy.agm.state_dict(), tuned.agm.state_dict()
    assert all(torch.allclose(sa[k], sb[k], rtol=0, atol=1e-20) for k in sa)
    with pytest.raises(ValueError, match="policy config mismatch.*feature_pool"):
        train_agm(replace(tune, policy="tiny"), tmp_path / "c2")


def test_proprio_false_trains_a_head_without_proprioception(tmp_path):
    """`proprio=false`: the AGM sees only the features and the instruction, as VPP's head; it acts without robot_obs."""
    import numpy as np

    vpm_and_cache(tmp_path, 4)
    loop = LoopConfig(steps=1, batch_size=2, log_every=1, checkpoint_every=10, device="cpu", tensorboard=False,
                      threads=1)  # fmt: skip
    cfg = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, proprio=False, loop=loop)
    train_agm(cfg, tmp_path / "a")
    policy = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy")
    assert not policy.uses_proprio and policy.cfg.agm.proprio_dim == 0
    obs = {c: np.zeros((2, 64, 64, 3), np.uint8) for c in policy.cfg.cameras}  # no robot_obs needed
    assert policy.predict_actions(obs, np.zeros((2, 384), np.float32)).shape == (2, 10, 7)
    with pytest.raises(ValueError, match="'proprio'.*differs from init"):
        train_agm(replace(cfg, proprio=True, init=str(tmp_path / "a" / "policy")), tmp_path / "b")


def test_sigma_density_keys_train_and_store_the_head_s_density(tmp_path):
    """`sigma_p_mean` / `sigma_p_std`: a fresh head trains with ln σ ~ N(μ, s²) and stores it; a fine-tune keeps it."""
    from vampo.config import load_config
    from vampo.pipeline.train_agm import STAGE

    vpm_and_cache(tmp_path, 4)
    loop = LoopConfig(steps=1, batch_size=2, log_every=1, checkpoint_every=10, device="cpu", tensorboard=False,
                      threads=1)  # fmt: skip
    cfg = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, sigma_p_mean=0.5,
                         sigma_p_std=0.25, loop=loop)  # fmt: skip
    train_agm(cfg, tmp_path / "a")
    policy = VideoActionPolicy.from_pretrained(tmp_path / "a" / "policy")
    assert (policy.cfg.agm.p_mean, policy.cfg.agm.p_std) == (0.5, 0.25)
    ln = policy.agm.training_sigmas(20_000, torch.Generator().manual_seed(0), "cpu").log()
    assert abs(float(ln.mean()) - 0.5) < 0.01 and abs(float(ln.std()) - 0.25) < 0.01
    fresh = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, loop=loop)
    assert VideoActionPolicy(policy.vpm, TINY_POLICY).agm.pre.p_mean == -1.2  # the presets keep EDM's density
    init = replace(fresh, init=str(tmp_path / "a" / "policy"))
    train_agm(init, tmp_path / "b")  # the keys unset: init's density
    assert VideoActionPolicy.from_pretrained(tmp_path / "b" / "policy").cfg.agm.p_mean == 0.5
    with pytest.raises(ValueError, match="'sigma_p_mean'.*differs from init"):
        train_agm(replace(init, sigma_p_mean=-1.2), tmp_path / "c2")
    suite = load_config(TrainAGMConfig, "suite", stage=STAGE)  # the demo suite's recipe: pooled + N(0, 2²)
    assert (suite.policy, suite.sigma_p_mean, suite.sigma_p_std) == ("tiny_pooled", 0.0, 2.0)
    assert suite.feature_dtype == "fp32"  # bf16 is 8× slower on CPUs without bf16 units
    pooled = load_config(TrainAGMConfig, "pooled", stage=STAGE)  # suite's file starts from it (`preset: pooled`)
    assert suite.loop == replace(pooled.loop, eval_every=1000) and suite.heldout == pooled.heldout
    tuned = replace(suite, vpm=fresh.vpm, latents=fresh.latents, heldout=0, loop=loop, feature_dtype="fp32")
    train_agm(replace(tuned, sigma_p_mean=0.5, sigma_p_std=0.25, policy="tiny", init=init.init), tmp_path / "f")
    with pytest.raises(ValueError, match="'policy' .* and 'init' disagree.*p_mean"):  # the preset's 0.0 is not init's
        train_agm(replace(tuned, policy="tiny", init=init.init), tmp_path / "g")
    with pytest.raises(ValueError, match="'sigma_p_std' must be > 0"):
        train_agm(replace(fresh, sigma_p_std=0.0), tmp_path / "d")
    with pytest.raises(ValueError, match="set a lognormal density; preset 'vpp'"):
        train_agm(replace(fresh, policy="vpp", sigma_p_mean=0.0), tmp_path / "e")


def test_feature_file_is_reused_only_for_the_same_extraction(tmp_path, monkeypatch, caplog):
    """`feature_file`: a second head on the same VPM, cache, windows and seed reads the stored features; another
    seed (another x_T per window) extracts them again."""
    import vampo.pipeline.train_agm as stage

    vpm_and_cache(tmp_path, 6)
    loop = LoopConfig(steps=1, batch_size=2, log_every=1, checkpoint_every=10, device="cpu", tensorboard=False,
                      threads=1)  # fmt: skip
    file = tmp_path / "feats" / "f.safetensors"
    base = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, loop=loop,
                          feature_file=str(file))  # fmt: skip
    calls = []
    real = stage.extract_features
    monkeypatch.setattr(stage, "extract_features", lambda *a, **k: calls.append(1) or real(*a, **k))
    m1 = train_agm(base, tmp_path / "a", progress=False)
    assert file.is_file() and len(calls) == 1
    m2 = train_agm(replace(base, proprio=False), tmp_path / "b", progress=False)  # another head, the same features
    assert len(calls) == 1
    m3 = train_agm(base, tmp_path / "c2", progress=False)
    assert len(calls) == 1 and m3["loss"] == m1["loss"]  # read back bit for bit: the same run's loss
    assert not VideoActionPolicy.from_pretrained(tmp_path / "b" / "policy").uses_proprio and "loss" in m2
    with caplog.at_level("WARNING"):
        train_agm(replace(base, loop=replace(loop, seed=1)), tmp_path / "d", progress=False)
    assert len(calls) == 2 and "['seed']" in caplog.text
    with pytest.raises(ValueError, match="'feature_file' keeps the feature cache on disk: it needs feature_cache"):
        train_agm(replace(base, feature_cache=False), tmp_path / "e", progress=False)


def test_one_frame_cache_trains_the_agm_and_no_vpm(tmp_path):
    """`vampo encode num_frames=1` (the AGM reads only a window's first frame) feeds train-agm; the VPM stages,
    which learn clips, refuse it by name."""
    import re

    from vampo.pipeline.post_train import PostTrainConfig, post_train
    from vampo.pipeline.pretrain_vpm import PretrainVPMConfig, pretrain_vpm

    vpm_and_cache(tmp_path, 4, num_frames=1)
    loop = LoopConfig(steps=1, batch_size=2, log_every=1, checkpoint_every=10, device="cpu", tensorboard=False,
                      threads=1)  # fmt: skip
    assert "loss" in train_agm(TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2,
                                              loop=loop), tmp_path / "a", progress=False)  # fmt: skip
    with pytest.raises(ValueError, match=r"pretrain-vpm: the latent cache .*/c holds windows of 1 frame"):
        pretrain_vpm(PretrainVPMConfig(init=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=2, loop=loop),
                     tmp_path / "v")  # fmt: skip
    vpm_and_cache(tmp_path / "clips", 4)  # a clip cache beside it, the one-frame cache as its held-out part
    with pytest.raises(ValueError, match=re.escape(f"pretrain-vpm: the latent cache {tmp_path / 'c'} holds windows")):
        pretrain_vpm(PretrainVPMConfig(init=str(tmp_path / "vpm"), latents=str(tmp_path / "clips" / "c"),
                                       heldout_latents=str(tmp_path / "c"), heldout=2, loop=loop),
                     tmp_path / "w")  # fmt: skip
    with pytest.raises(ValueError, match="post-train: the latent cache .* holds windows of 1 frame"):
        post_train(PostTrainConfig(latents=str(tmp_path / "c"), heldout_latents=str(tmp_path / "c")), tmp_path / "p")


def test_closed_loop_evaluation_is_vampo_evaluate_s_headline(tmp_path):
    from vampo.envs.tabletop.environment import TabletopEval
    from vampo.pipeline.evaluate import EvaluateConfig, evaluate

    vpm_and_cache(tmp_path, 8)
    env = TabletopEval(num_chains=3, batch=3, chain_len=2, max_steps=12, scenes=["A"], suite="fixtures")
    loop = LoopConfig(steps=2, batch_size=2, log_every=1, eval_every=1, device="cpu", tensorboard=False, threads=1)
    cfg = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, loop=loop,
                         closed_loop=True, env=env)  # fmt: skip
    m = train_agm(cfg, tmp_path / "a")
    rows = [r for r in read_metrics(tmp_path / "a" / "metrics.jsonl") if "closed_loop_avg_len" in r]
    assert [r["step"] for r in rows] == [1, 2] and "heldout_action_mse" not in m
    res = evaluate(EvaluateConfig(policy=str(tmp_path / "a" / "policy"), env=env, record=0, device="cpu"),
                   tmp_path / "e", progress=False)  # fmt: skip
    assert m["closed_loop_avg_len"] == res["avg_len"] and m["closed_loop_first"] == res["success_in_a_row"][0]


@pytest.mark.slow
def test_closed_loop_metrics_are_vampo_evaluate_s_for_a_head_that_finishes_subtasks(tmp_path):
    """The hook's numbers equal `vampo evaluate`'s for the shipped suite head (the 2-step head above finishes
    nothing, so there both are 0)."""
    from vampo.data.text import SentenceEncoder
    from vampo.envs.protocol import get_env
    from vampo.envs.tabletop.environment import TabletopEval
    from vampo.models.assets import load_shipped_policy
    from vampo.pipeline.evaluate import EvaluateConfig, evaluate
    from vampo.pipeline.train_agm import closed_loop_metrics

    env = TabletopEval(num_chains=4, batch=4, chain_len=2, scenes=["A", "B", "C", "D"], suite="fixtures")
    m = closed_loop_metrics(load_shipped_policy("suite"), env, get_env("tabletop"), 0, "fp32", SentenceEncoder())
    res = evaluate(EvaluateConfig(policy="shipped:suite", env=env, record=0, device="cpu"), tmp_path / "e",
                   progress=False)  # fmt: skip
    assert m["closed_loop_first"] > 0
    assert m == {"closed_loop_first": res["success_in_a_row"][0], "closed_loop_avg_len": res["avg_len"]}


def test_closed_loop_settings_fail_before_the_run_folder(tmp_path):
    from vampo.envs.tabletop.environment import TabletopEval

    cfg = TrainAGMConfig(vpm="v", latents="c", closed_loop=True, env=TabletopEval(num_chains=0))
    with pytest.raises(ValueError, match=r"train-agm config key env\.num_chains must be >= 1"):
        train_agm(cfg, tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_closed_loop_metrics_read_the_environment_s_headline():
    from vampo.envs.protocol import EvalOutcome
    from vampo.pipeline.train_agm import closed_loop_metrics

    class FakeEnv:
        def __init__(self, outcome):
            self.outcome, self.calls = outcome, []

        def evaluate(self, settings, policy, seed, record, progress):
            self.calls.append((settings, seed, record, callable(policy)))
            return self.outcome

    chains = FakeEnv(EvalOutcome("chains", {"success_in_a_row": [0.5, 0.25], "avg_len": 0.75}, {}, []))
    assert closed_loop_metrics(object(), "S", chains, 3, encoder=object()) == {
        "closed_loop_first": 0.5, "closed_loop_avg_len": 0.75}  # fmt: skip
    assert chains.calls == [("S", 3, 0, True)]  # its settings and seed, no videos, a policy factory
    episodes = FakeEnv(EvalOutcome("episodes", {"mean_success": 0.4}, {}, []))
    assert closed_loop_metrics(object(), "S", episodes, 0, encoder=object()) == {"closed_loop_mean_success": 0.4}


def test_goal_noise_is_seeded_gaussian_and_changes_training(tmp_path):
    from vampo.pipeline.train_agm import noisy_goal

    goal = torch.zeros(4000, 384)
    a = noisy_goal(goal, 0.025, torch.Generator().manual_seed(1))
    assert torch.equal(a, noisy_goal(goal, 0.025, torch.Generator().manual_seed(1)))  # the step's generator decides
    assert abs(a.std().item() - 0.025) < 5e-4 and abs(a.mean().item()) < 5e-4
    assert a.norm(dim=1).mean().item() == pytest.approx(0.025 * 384**0.5, rel=0.02)  # the norm the comment cites
    assert noisy_goal(goal, 0.0, torch.Generator()) is goal

    vpm_and_cache(tmp_path, 8)
    loop = LoopConfig(steps=2, batch_size=2, log_every=1, device="cpu", tensorboard=False, threads=1, lr=1e-2)
    base = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, loop=loop)
    weights = {}
    for name, std in (("a", 0.0), ("b", 0.5)):
        train_agm(replace(base, goal_noise=std), tmp_path / name)
        weights[name] = load_file(str(latest_checkpoint(tmp_path / name) / "model.safetensors"))
    assert any(not torch.equal(weights["a"][k], weights["b"][k]) for k in weights["a"])
    with pytest.raises(ValueError, match="train-agm config key 'goal_noise' must be >= 0, got -0.1"):
        train_agm(replace(base, goal_noise=-0.1), tmp_path / "c2")


def test_without_a_vpm_copy_the_policy_folder_names_the_vpm_it_was_trained_on(tmp_path):
    import json

    from vampo.models.policy import vpm_dir

    vpm_and_cache(tmp_path, 4)
    loop = LoopConfig(steps=1, batch_size=2, log_every=1, device="cpu", tensorboard=False, threads=1)
    cfg = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "c"), heldout=0, save_vpm=False, loop=loop)
    train_agm(cfg, tmp_path / "runs" / "a")
    folder = tmp_path / "runs" / "a" / "policy"
    assert not (folder / "vpm").exists()
    assert json.loads((folder / "vampo_policy.json").read_text())["vpm"] == "../../../vpm"  # relative: the tree moves
    assert vpm_dir(folder) == (tmp_path / "vpm").resolve()
    VideoActionPolicy.from_pretrained(folder)  # loads its VPM through the reference


def test_twin_mixed_goal_moves_twins_along_their_segment_only():
    from vampo.pipeline.train_agm import twin_mixed_goal

    g = torch.Generator().manual_seed(0)
    goal = torch.randn(200, 8)
    table = {"close_drawer": torch.randn(3, 8), "turn_off_led": torch.randn(2, 8)}
    tasks = ["open_drawer"] * 100 + ["push_left"] * 50 + ["turn_on_led"] * 50  # turn_on_led's twin has a bank
    out = twin_mixed_goal(goal, tasks, table, 1.0, g)
    assert torch.equal(out[100:150], goal[100:150])  # no twin: the goal stays
    for i, twin in ((0, "close_drawer"), (150, "turn_off_led")):
        for j in range(i, i + 50):
            d = out[j] - goal[j]  # = λ (bank row − goal), λ in [0, 1], for one of the twin's rows
            lams = [(d @ (r - goal[j])) / (r - goal[j]).norm() ** 2 for r in table[twin]]
            assert any(0 <= lam <= 1 and torch.allclose(d, lam * (r - goal[j]), atol=1e-5)
                       for lam, r in zip(lams, table[twin], strict=True))  # fmt: skip
    again = twin_mixed_goal(goal, tasks, table, 1.0, torch.Generator().manual_seed(0))
    assert torch.equal(out, again)  # the step's generator decides
    half = twin_mixed_goal(goal, tasks, table, 0.5, torch.Generator().manual_seed(1))
    moved = (half[:100] != goal[:100]).any(dim=1).float().mean().item()
    assert 0.3 < moved < 0.7  # about p of the twins' goals move
    assert twin_mixed_goal(goal, tasks, table, 0.0, g) is goal


class _Twins(torch.utils.data.Dataset):
    """Synthetic windows with push_left/right renamed to a fixture's exclusive pair (open/close drawer)."""

    def __init__(self, n):
        from vampo.models.synthetic import SyntheticWindows

        self.base = SyntheticWindows(n=n, num_frames=2, size=64)

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = dict(self.base[i])
        item["task"] = {"push_left": "open_drawer", "push_right": "close_drawer"}.get(item["task"], item["task"])
        return item


def test_goal_twin_mix_trains_on_mixed_goals_and_needs_twins(tmp_path):
    from vampo.data.latents import LatentDataset, encode_windows
    from vampo.models.vae import encode_video, frames_to_tensor
    from vampo.pipeline.train_agm import twin_goal_table, window_strings

    vpm = vpm_and_cache(tmp_path, 8)
    with torch.no_grad():
        encode_windows(_Twins(16), lambda f: encode_video(vpm.vae, frames_to_tensor(f, 64)), tmp_path / "tw",
                       shard_size=8)  # fmt: skip
    ds = LatentDataset(tmp_path / "tw")
    tasks = window_strings(ds, "task", list(range(16)))
    assert tasks == [ds[j]["task"] for j in range(16)] and "open_drawer" in tasks and "close_drawer" in tasks
    policy = VideoActionPolicy(vpm, TINY_POLICY, vpm.text_encoder_or(None))
    table = twin_goal_table(policy, ds, list(range(16)), tasks, torch.device("cpu"))
    assert set(table) == set(tasks) and all(v.shape == (1, 384) for v in table.values())  # one sentence per task
    assert torch.allclose(table["open_drawer"][0], ds[tasks.index("open_drawer")]["lang_emb"])

    loop = LoopConfig(steps=2, batch_size=4, log_every=1, device="cpu", tensorboard=False, threads=1, lr=1e-2)
    base = TrainAGMConfig(vpm=str(tmp_path / "vpm"), latents=str(tmp_path / "tw"), heldout=0, loop=loop)
    weights = {}
    for name, p in (("a", 0.0), ("b", 1.0)):
        train_agm(replace(base, goal_twin_mix=p), tmp_path / name)
        weights[name] = load_file(str(latest_checkpoint(tmp_path / name) / "model.safetensors"))
    assert any(not torch.equal(weights["a"][k], weights["b"][k]) for k in weights["a"])
    with pytest.raises(ValueError, match="'goal_twin_mix' is a probability in \\[0, 1\\], got 1.5"):
        train_agm(replace(base, goal_twin_mix=1.5), tmp_path / "c2")
    with pytest.raises(ValueError, match="no task of .* has its exclusive twin among the training windows"):
        train_agm(replace(base, latents=str(tmp_path / "c"), goal_twin_mix=0.5), tmp_path / "c3")
