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


def test_shipped_names():
    assert assets.shipped_name("shipped") == "tiny" and assets.shipped_name("shipped:suite") == "suite"
    assert assets.shipped_name("runs/agm/policy") is None
    with pytest.raises(ValueError, match=r"no shipped policy 'nope' \(shipped: shipped:tiny, shipped:suite\)"):
        assets.shipped_name("shipped:nope")
    with pytest.raises(FileNotFoundError, match=r"evaluate config key 'policy': policy folder not found: /no/such"):
        assets.policy_dir("/no/such", "evaluate config key 'policy'")


def test_a_policy_folder_may_name_its_vpm_instead_of_holding_a_copy(tmp_path):
    import json

    import torch

    from vampo.models.policy import VAMPO_POLICY_JSON, VideoActionPolicy, vpm_dir

    policy = assets.load_shipped_policy()
    heads = tmp_path / "runs" / "heads"
    policy.save_pretrained(heads, save_vpm=False, vpm_ref=assets.TINY_POLICY_DIR / "vpm")
    assert not (heads / "vpm").exists()
    ref = json.loads((heads / VAMPO_POLICY_JSON).read_text())["vpm"]
    assert not ref.startswith("/") and vpm_dir(heads) == (assets.TINY_POLICY_DIR / "vpm").resolve()
    again = VideoActionPolicy.from_pretrained(heads)
    for (name, a), b in zip(policy.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b), name  # the VPM read through the reference, the heads from the folder
    # a self-contained folder's own vpm/ wins; a folder with neither, or a dangling reference, names the file and key
    assert vpm_dir(assets.TINY_POLICY_DIR) == assets.TINY_POLICY_DIR / "vpm"
    meta = json.loads((heads / VAMPO_POLICY_JSON).read_text())
    (heads / VAMPO_POLICY_JSON).write_text(json.dumps({**meta, "vpm": "../gone"}))
    with pytest.raises(FileNotFoundError, match=r"vampo_policy.json: key 'vpm' names '../gone'"):
        VideoActionPolicy.from_pretrained(heads)
    (heads / VAMPO_POLICY_JSON).write_text(json.dumps({k: v for k, v in meta.items() if k != "vpm"}))
    with pytest.raises(FileNotFoundError, match=r"has no vpm/ and its vampo_policy.json names no 'vpm' folder"):
        VideoActionPolicy.from_pretrained(heads)


def test_shipped_suite_policy_is_the_tiny_vpm_with_the_suite_head():
    from vampo.models.policy import VAMPO_POLICY_JSON, vpm_dir

    # one copy of the VPM in the package: the suite head names the tiny policy's
    assert not (assets.SUITE_POLICY_DIR / "vpm").exists()
    assert vpm_dir(assets.SUITE_POLICY_DIR) == (assets.TINY_POLICY_DIR / "vpm").resolve()
    assert (assets.SUITE_POLICY_DIR / VAMPO_POLICY_JSON).is_file()
    policy = assets.load_shipped_policy("suite")  # raises naming every field that differs from SUITE_POLICY
    assert policy.cfg == assets.SUITE_POLICY and (policy.cfg.agm.p_mean, policy.cfg.agm.p_std) == (0.0, 2.0)
    assert assets.policy_dir("shipped:suite", "k") == assets.SUITE_POLICY_DIR
    from vampo.pipeline.encode import _vpm_folder  # `vampo encode vae=src/vampo/assets/suite_policy` finds the VAE

    assert _vpm_folder(assets.SUITE_POLICY_DIR) == (assets.TINY_POLICY_DIR / "vpm").resolve()
    assert _vpm_folder(assets.TINY_POLICY_DIR) == assets.TINY_POLICY_DIR / "vpm"
