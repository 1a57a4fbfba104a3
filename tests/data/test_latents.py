"""Latent cache: round trip, resumption after an interrupted encode, and errors naming the file."""

from __future__ import annotations

import json

import pytest
import torch

from vampo.data.latents import LatentDataset, collate_latents, encode_windows, shard_name
from vampo.models.synthetic import SyntheticWindows


def _pool(frames: torch.Tensor) -> torch.Tensor:
    """A stand-in 'VAE': uint8 (N, F, H, W, 3) → (N, F, 3, H/4, W/4) floats."""
    x = frames.permute(0, 1, 4, 2, 3).float() / 255
    n, f = x.shape[:2]
    return torch.nn.functional.avg_pool2d(x.flatten(0, 1), 4).reshape(n, f, 3, x.shape[-2] // 4, -1)


def test_round_trip(tmp_path):
    ds = SyntheticWindows(n=7, num_frames=3, size=16)
    encode_windows(ds, _pool, tmp_path / "c", shard_size=3, batch_size=2)
    cache = LatentDataset(tmp_path / "c")
    assert len(cache) == 7 and sorted(p.name for p in (tmp_path / "c").glob("shard_*")) == [
        shard_name(i) for i in range(3)
    ]
    for i in (0, 4, 6):
        item, src = cache[i], ds[i]
        assert torch.equal(item["latents"], _pool(src["rgb_static"][None])[0])
        assert torch.equal(item["latents_gripper"], _pool(src["rgb_gripper"][None])[0])
        assert torch.equal(item["actions"], src["actions"]) and torch.equal(item["lang_emb"], src["lang_emb"])
        assert item["task"] == src["task"] and item["lang"] == src["lang"] and int(item["episode"]) == i
    b = collate_latents([cache[0], cache[1]])
    assert b["latents"].shape == (2, 3, 3, 4, 4) and b["task"] == [cache[0]["task"], cache[1]["task"]]
    assert cache[-1]["index"] == 6
    with pytest.raises(IndexError):
        cache[7]


def test_resume_after_interruption_matches_uninterrupted(tmp_path):
    ds = SyntheticWindows(n=6, num_frames=2, size=16)
    calls = {"n": 0}

    def flaky(frames):
        calls["n"] += 1
        if calls["n"] == 2:  # dies inside the second shard (one VAE call per shard here)
            raise KeyboardInterrupt
        return _pool(frames)

    with pytest.raises(KeyboardInterrupt):
        encode_windows(ds, flaky, tmp_path / "c", shard_size=2, batch_size=2, gripper=False)
    with pytest.raises(ValueError, match="incomplete"):
        LatentDataset(tmp_path / "c")
    with pytest.raises(ValueError, match="--resume"):
        encode_windows(ds, _pool, tmp_path / "c", shard_size=2, batch_size=2, gripper=False)
    with pytest.raises(ValueError, match="cannot resume"):
        encode_windows(ds, _pool, tmp_path / "c", shard_size=3, batch_size=2, gripper=False, resume=True)
    seen = []
    encode_windows(ds, lambda f: seen.append(1) or _pool(f), tmp_path / "c", 2, 2, gripper=False, resume=True)
    assert len(seen) == 2  # only the two missing shards were encoded
    encode_windows(ds, _pool, tmp_path / "ref", shard_size=2, batch_size=2, gripper=False)
    a, b = LatentDataset(tmp_path / "c"), LatentDataset(tmp_path / "ref")
    assert all(torch.equal(a[i]["latents"], b[i]["latents"]) for i in range(6))
    assert "latents_gripper" not in a[0]


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        LatentDataset(tmp_path)
    encode_windows(SyntheticWindows(n=4, num_frames=2, size=16), _pool, tmp_path / "c", shard_size=2)
    (tmp_path / "c" / shard_name(1)).unlink()
    with pytest.raises(FileNotFoundError, match=shard_name(1)):
        LatentDataset(tmp_path / "c")
    (tmp_path / "c" / "meta.json").write_text(json.dumps({"num_windows": "x"}))
    with pytest.raises(ValueError, match="num_windows"):
        LatentDataset(tmp_path / "c")
