"""Checkpoint configs are complete and typed: a missing or wrongly typed key is an error naming file and key."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file, save_file

from vampo.config import config_to_dict
from vampo.models import assets
from vampo.models.checkpoint import read_state_dict
from vampo.models.policy import VideoActionPolicy
from vampo.models.presets import (
    LEGACY_OPTIONAL,
    AGMConfig,
    ConditioningConfig,
    PolicyConfig,
    VideoFormerConfig,
    config_from_json,
)
from vampo.models.vpm import VideoPredictionModel

SHIPPED = assets.TINY_POLICY_DIR
# json file (relative to the policy folder) -> (section holding the config, or None for the whole file)
FILES = {
    "vpm/vampo_vpm.json": "cond",
    "vampo_policy.json": "policy",
    "video_former/config.json": None,
    "agm/config.json": None,
}
def _legacy(rel: str, key: str) -> bool:
    """Whether `key` of file `rel` may be absent (`LEGACY_OPTIONAL`: a checkpoint older than the key)."""
    if rel == "vampo_policy.json":
        part, _, leaf = key.split(".", 1)[-1].rpartition(".")
        cls = {"": PolicyConfig, "agm": AGMConfig, "video_former": VideoFormerConfig}.get(part)
    else:
        cls, leaf = {"agm/config.json": AGMConfig, "video_former/config.json": VideoFormerConfig}.get(rel), key
    return cls is not None and leaf in LEGACY_OPTIONAL.get(cls, ())

pytestmark = pytest.mark.skipif(not (SHIPPED / "vampo_policy.json").is_file(), reason="no shipped tiny policy")


def _leaves(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, value) of every key of a nested JSON object, the nested objects themselves included."""
    out = []
    for k, v in d.items():
        out.append((prefix + k, v))
        if isinstance(v, dict):
            out += _leaves(v, f"{prefix}{k}.")
    return out


def _cases() -> list[tuple[str, str]]:
    if not (SHIPPED / "vampo_policy.json").is_file():
        return []
    cases = []
    for rel, section in FILES.items():
        data = json.loads((SHIPPED / rel).read_text())
        if section:
            cases.append((rel, "format"))
        for key, _ in _leaves(data[section] if section else data):
            cases.append((rel, f"{section}.{key}" if section else key))
    return cases


CASES = _cases()


def _wrong(v: object) -> object:
    """A JSON value of the wrong type for a key currently holding `v`."""
    if isinstance(v, bool):
        return "true"
    if isinstance(v, int):
        return 1.5
    if isinstance(v, float):
        return "0.5"
    if isinstance(v, str):
        return 3
    if isinstance(v, list):
        return "[]"
    return []  # an object


def _edit(data: dict, dotted: str, value: object = None, delete: bool = False) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        data = data[p]
    if delete:
        del data[last]
    else:
        data[last] = value


@pytest.fixture
def policy_dir(tmp_path) -> Path:
    """The shipped policy folder: json files copied (to edit), weight folders linked (read only)."""
    root = tmp_path / "policy"
    for rel in FILES:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED / rel, root / rel)
    for sub in ("video_former", "agm"):
        (root / sub / "model.safetensors").symlink_to(SHIPPED / sub / "model.safetensors")
    for sub in ("unet", "vae"):
        (root / "vpm" / sub).symlink_to(SHIPPED / "vpm" / sub)
    return root


def _load(root: Path, rel: str) -> None:
    """The loader that reads `rel` (stops at the config errors these tests provoke, before weights matter)."""
    if rel.startswith("vpm/"):
        VideoPredictionModel.from_pretrained(root / "vpm")
    else:
        VideoActionPolicy.from_pretrained(root, vpm=object())  # config errors come before the VPM is touched


@pytest.mark.parametrize(("rel", "key"), [c for c in CASES if not _legacy(*c)], ids=str)
def test_missing_key_names_file_and_key(policy_dir, rel, key):
    path = policy_dir / rel
    data = json.loads(path.read_text())
    _edit(data, key, delete=True)
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError) as e:
        _load(policy_dir, rel)
    msg = str(e.value)
    assert str(path) in msg and f"'{key}'" in msg and "missing" in msg, msg


@pytest.mark.parametrize(("rel", "key"), CASES, ids=str)
def test_wrongly_typed_value_names_file_key_type_and_value(policy_dir, rel, key):
    path = policy_dir / rel
    data = json.loads(path.read_text())
    holder = data
    for p in key.split(".")[:-1]:
        holder = holder[p]
    bad = _wrong(holder[key.split(".")[-1]])
    _edit(data, key, bad)
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError) as e:
        _load(policy_dir, rel)
    msg = str(e.value)
    assert str(path) in msg and f"'{key}'" in msg and repr(bad) in msg and "must be" in msg, msg


@pytest.mark.parametrize(
    ("cls", "key", "value", "expected"),
    [
        (ConditioningConfig, "residual", 1, "true/false"),  # 1 is not True: JSON booleans are spelled true/false
        (ConditioningConfig, "sigma_data", float("nan"), "finite"),
        (ConditioningConfig, "text_encoder", "bert", "one of ['minilm', 'clip']"),
        (ConditioningConfig, "feature_blocks", [0, "1"], "a list (an integer each)"),
        (AGMConfig, "chunk", True, "an integer"),
        (PolicyConfig, "cameras", "rgb_static", "a list (a string each)"),
    ],
)
def test_near_miss_values_are_refused(cls, key, value, expected):
    data = config_to_dict(cls())
    data[key] = value
    with pytest.raises(ValueError) as e:
        config_from_json(cls, data, "some.json")
    msg = str(e.value)
    assert msg.startswith("some.json:") and f"'{key}'" in msg and expected in msg and repr(value) in msg, msg


def test_ints_for_floats_and_lists_for_tuples_are_read_as_written():
    data = config_to_dict(ConditioningConfig())
    data["sigma_max"] = 700
    back = config_from_json(ConditioningConfig, data, "x.json")
    assert back == ConditioningConfig() and isinstance(back.sigma_max, float) and back.feature_blocks == (0, 1)
    assert config_from_json(PolicyConfig, config_to_dict(assets.TINY_POOLED_POLICY), "x") == assets.TINY_POOLED_POLICY


def test_legacy_keys_may_be_absent_and_mean_the_old_behaviour(caplog):
    """Keys newer than some written heads: absent = the behaviour of that time (num_tokens 0, arch vampo, …)."""
    assert LEGACY_OPTIONAL == {
        VideoFormerConfig: {"num_tokens", "arch"},
        PolicyConfig: {"goal"},
        AGMConfig: {"proprio_dim", "arch", "schedule", "sigma_density", "attn_dropout", "resid_dropout", "mlp_dropout",
                    "p_mean", "p_std"},
    }
    agm = config_to_dict(AGMConfig())
    for k in LEGACY_OPTIONAL[AGMConfig]:
        del agm[k]
    assert config_from_json(AGMConfig, agm, "agm.json") == AGMConfig()
    vf = config_to_dict(VideoFormerConfig(num_tokens=32))
    del vf["num_tokens"]
    with caplog.at_level("WARNING"):
        assert config_from_json(VideoFormerConfig, vf, "vf.json").num_tokens == 0
    assert "vf.json" in caplog.text and "'num_tokens'" in caplog.text


def test_a_legacy_fill_in_that_is_wrong_fails_on_the_weights(policy_dir):
    """The shipped head has 32 position embeddings and a proprio projection: filled-in zeros cannot load it."""
    for rel, key in (
        ("vampo_policy.json", "policy.video_former.num_tokens"),
        ("video_former/config.json", "num_tokens"),
    ):
        data = json.loads((policy_dir / rel).read_text())
        _edit(data, key, delete=True)
        (policy_dir / rel).write_text(json.dumps(data))
    vpm = VideoPredictionModel.from_pretrained(policy_dir / "vpm", with_vae=False)
    with pytest.raises(ValueError, match=r"video_former: checkpoint does not match the model .*token_pos_emb"):
        VideoActionPolicy.from_pretrained(policy_dir, vpm=vpm)


def test_format_must_be_the_one_this_code_writes(policy_dir):
    path = policy_dir / "vpm" / "vampo_vpm.json"
    data = json.loads(path.read_text())
    data["format"] = 2
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"vampo_vpm\.json: key 'format' must be 1"):
        VideoPredictionModel.from_pretrained(policy_dir / "vpm")


def test_broken_folders_name_what_is_missing(policy_dir, tmp_path):
    (policy_dir / "vpm" / "unet").unlink()
    with pytest.raises(FileNotFoundError, match=r"vpm: no unet/ folder"):
        VideoPredictionModel.from_pretrained(policy_dir / "vpm")
    (policy_dir / "vampo_policy.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"vampo_policy\.json"):
        VideoActionPolicy.from_pretrained(policy_dir)
    with pytest.raises(FileNotFoundError, match="policy checkpoint folder not found"):
        VideoActionPolicy.from_pretrained(tmp_path / "nothing")


def test_torn_weight_files_name_the_file(tmp_path):
    state = load_file(str(SHIPPED / "agm" / "model.safetensors"))
    keys = sorted(state)
    # a sharded checkpoint whose second shard is torn
    save_file({k: state[k] for k in keys[:3]}, str(tmp_path / "a.safetensors"))
    save_file({k: state[k] for k in keys[3:]}, str(tmp_path / "b.safetensors"))
    (tmp_path / "b.safetensors").write_bytes((tmp_path / "b.safetensors").read_bytes()[:-10])
    index = {"weight_map": {k: "a.safetensors" if i < 3 else "b.safetensors" for i, k in enumerate(keys)}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match=r"b\.safetensors: not a readable safetensors file"):
        read_state_dict(tmp_path, "model.safetensors")
    (tmp_path / "model.safetensors").write_bytes((SHIPPED / "agm" / "model.safetensors").read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"model\.safetensors: not a readable safetensors file"):
        read_state_dict(tmp_path, "model.safetensors")


def test_vae_config_without_the_vae_uses_diffusers_defaults(tmp_path):
    """Describing a VAE from its config.json (with_vae=False) and building it must agree on absent keys."""
    from vampo.models.vae import load_vae, vae_config_from_json, vae_config_of

    folder = tmp_path / "vae"
    shutil.copytree(SHIPPED / "vpm" / "vae", folder)
    raw = json.loads((folder / "config.json").read_text())
    raw.pop("layers_per_block")  # 1, diffusers' default too
    (folder / "config.json").write_text(json.dumps(raw))
    assert vae_config_from_json(raw, "x") == vae_config_of(load_vae(folder))
    del raw["sample_size"]  # diffusers builds 32; the description once said 64
    assert vae_config_from_json(raw, "x").sample_size == 32


def test_shipped_policy_still_loads():
    policy = assets.load_shipped_policy()
    assert policy.cfg == assets.TINY_POOLED_POLICY
    assert math.isclose(policy.vpm.cfg.cond.sigma_data, 0.1) and policy.vpm.cfg.cond.residual
