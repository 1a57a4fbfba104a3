"""A converted VPP release (CLIP-conditioned, VPP's heads, 256² frames, 16 frames) through every stage:
convert → encode → post-train (1 iteration) → train-agm (a few steps) → evaluate (1 chain) → analyze er."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calvin_fixtures import fake_episode
from vampo.cli import main
from vampo.data.calvin import CalvinWriter
from vampo.data.latents import LatentDataset
from vpp_release import write_vpp_release


class _NoEmbedding:
    """The split's MiniLM `lang_emb` column (a CLIP policy never reads it)."""

    def encode(self, texts):
        return np.zeros((len(texts), 384), np.float32)


@pytest.mark.slow
def test_a_converted_vpp_release_runs_every_stage(tmp_path, capsys):
    rel = write_vpp_release(tmp_path / "release")
    conv = tmp_path / "policy"
    assert main(["convert", "vpp", "--svd", str(rel.svd), "--policy", str(rel.policy), "--clip", str(rel.clip),
                 "--out", str(conv)]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["dropped"] == 13

    w = CalvinWriter(tmp_path / "split")
    spans = [(0, 29, "open the drawer", "open_drawer"), (30, 59, "push the block", "push_block")]
    w.add_episode(fake_episode(60, np.random.default_rng(0)), spans, "A")
    w.flush(_NoEmbedding())
    cache = tmp_path / "cache"
    # vae= a policy folder: its vpm/ VAE, at the VPM's own 256² (not the VAE config's 768)
    assert main(["encode", "--out", str(cache), f"data={tmp_path / 'split'}", f"vae={conv}", "num_frames=16",
                 "frame_stride=1", "every=8", "limit=2", "batch_size=2", "device=cpu"]) == 0  # fmt: skip
    item = LatentDataset(cache)[0]
    assert item["latents"].shape == (16, 4, 32, 32) and item["lang"] in ("open the drawer", "push the block")

    post = tmp_path / "post"
    assert main(["post-train", "--out", str(post), f"policy={conv / 'vpm'}", f"latents={cache}", "eval_size=1",
                 "grpo.group_size=2", "grpo.num_steps=3", "grpo.sigma_max=700", "loop.steps=1", "loop.batch_size=1",
                 "loop.eval_every=1", "loop.progress=false", "loop.checkpoint_every=100"]) == 0  # fmt: skip
    assert (post / "policy" / "text_encoder").is_dir()  # the post-trained VPM keeps its CLIP text model

    agm = tmp_path / "agm"
    assert main(["train-agm", "--out", str(agm), f"vpm={post / 'policy'}", f"latents={cache}", f"init={conv}",
                 "policy=null", "heldout=1", "loop.steps=2", "loop.batch_size=2", "loop.progress=false",
                 "loop.checkpoint_every=100"]) == 0  # fmt: skip
    trained = agm / "policy"
    assert json.loads((trained / "vampo_policy.json").read_text())["policy"]["goal"] == "openai_clip"

    ev = tmp_path / "eval"
    assert main(["evaluate", "--out", str(ev), f"policy={trained}", "env.num_chains=1", "env.chain_len=2",
                 "env.max_steps=20", "env.batch=1", "record=0"]) == 0  # fmt: skip
    res = json.loads((ev / "results.json").read_text())
    assert res["num_chains"] == 1 and 0 <= res["avg_len"] <= 2

    er = tmp_path / "er"
    assert main(["analyze", "er", "--out", str(er), f"policies={{base: {conv}, post: {trained}}}", "states=1",
                 "projection_dim=2", f"latents={cache}"]) == 0  # fmt: skip
    out = json.loads((er / "er.json").read_text())
    assert set(out) == {"base", "post"} and all(v["avg_er"] >= 1.0 for v in out.values())
