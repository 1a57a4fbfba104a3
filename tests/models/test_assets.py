"""Shipped tiny checkpoints: present → stored configs match the presets; absent → the error names the build."""

from __future__ import annotations

import pytest

from vampo.models import assets


def test_shipped_policy_matches_presets_or_names_the_build_commands():
    if not (assets.TINY_POLICY_DIR / "vampo_policy.json").is_file():
        with pytest.raises(FileNotFoundError) as e:
            assets.shipped_policy_dir()
        assert "vampo pretrain-vpm --preset full" in str(e.value) and "vampo train-agm --preset pooled" in str(e.value)
        return
    policy = assets.load_shipped_policy()  # raises naming every field that differs from the presets
    assert policy.cfg == assets.TINY_POOLED_POLICY  # 4 × 4-pooled first-step features
    assert policy.vpm.cfg.unet == assets.TINY_VPM.unet
