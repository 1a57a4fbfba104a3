"""`vampo encode`: a tiny VAE turns windows into a latent cache with the documented keys and shapes."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from vampo.data.latents import LatentDataset
from vampo.models.presets import TINY_VPM, VAEConfig
from vampo.models.synthetic import SyntheticWindows
from vampo.models.vae import build_vae, encode_video, frames_to_tensor
from vampo.pipeline.encode import EncodeConfig, encode


def test_encode_writes_scaled_latents(tmp_path):
    torch.manual_seed(0)
    vae = build_vae(VAEConfig(scaling_factor=0.5)).eval()
    vae.save_pretrained(tmp_path / "vpm" / "vae")  # a folder holding vae/: its vae/ is used
    ds = SyntheticWindows(n=5, num_frames=2, size=48)
    cfg = EncodeConfig(vae=str(tmp_path / "vpm"), shard_size=4, batch_size=2, limit=3, device="cpu")
    with pytest.raises(ValueError, match="'image_size' is 0 .* bare VAE folder"):
        encode(cfg, tmp_path / "cache0", dataset=ds)
    assert not (tmp_path / "cache0").exists()  # nothing written
    cfg = replace(cfg, image_size=64)
    encode(cfg, tmp_path / "cache", dataset=ds)
    cache = LatentDataset(tmp_path / "cache")
    assert len(cache) == 3
    item = cache[1]
    assert item["latents"].shape == (2, 4, 16, 16) == item["latents_gripper"].shape
    assert item["actions"].shape == (10, 7) and item["lang_emb"].shape == (384,) and item["robot_obs"].shape == (15,)
    with torch.no_grad():
        expect = encode_video(vae, frames_to_tensor(ds[1]["rgb_static"][None], TINY_VPM.vae.sample_size))[0]
    assert torch.allclose(item["latents"], expect, atol=1e-6)
    assert cache.meta["source"]["vae_scaling_factor"] == 0.5


def test_pad_end_encodes_a_window_at_every_annotated_frame(tmp_path):
    import numpy as np
    import pytest

    from calvin_fixtures import fake_episode
    from vampo.data.calvin import CalvinWriter

    ep = fake_episode(9, np.random.default_rng(0))

    class Enc:
        def encode(self, texts):
            return np.ones((len(texts), 384), np.float32)

    w = CalvinWriter(tmp_path / "split")
    w.add_episode(ep, [(0, 4, "open the drawer", "open_drawer"), (5, 8, "turn on the led", "turn_on_led")], "A")
    w.flush(Enc())
    build_vae(VAEConfig()).save_pretrained(tmp_path / "vae")
    cfg = EncodeConfig(data=str(tmp_path / "split"), vae=str(tmp_path / "vae"), image_size=64, num_frames=8,
                       frame_stride=4, shard_size=4, device="cpu")  # fmt: skip
    with pytest.raises(ValueError, match="no windows"):  # 28-step clips do not fit 5- and 4-frame subtasks
        encode(cfg, tmp_path / "plain")
    cfg.pad_end = True
    cache = LatentDataset(encode(cfg, tmp_path / "padded"))
    assert len(cache) == 5 + 4 and cache.meta["source"]["pad_end"] is True
    assert [int(cache[i]["frame"]) for i in range(9)] == list(range(9))
    torch.testing.assert_close(cache[8]["actions"], torch.as_tensor(ep["rel_actions"][[8] * 10], dtype=torch.float32))
