from dataclasses import dataclass, field
from typing import Literal

import pytest

from vampo.config import ConfigError, config_from_file, load_config, parse_overrides, save_config


@dataclass
class Optim:
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)


@dataclass
class Cfg:
    steps: int = 10
    name: str = "x"
    algo: Literal["grpo", "ddpo"] = "grpo"
    resume: bool = False
    init: str | None = None
    optim: Optim = field(default_factory=Optim)


def test_preset_file_then_overrides(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("steps: 20\noptim:\n  lr: 0.001\n")
    cfg = load_config(Cfg, str(p), ["optim.betas=[0.5, 0.6]", "algo=ddpo", "init=null"])
    assert cfg.steps == 20 and cfg.optim.lr == 0.001 and cfg.optim.betas == (0.5, 0.6) and cfg.algo == "ddpo"
    assert cfg.init is None and cfg.name == "x"


def test_round_trip(tmp_path):
    cfg = load_config(Cfg, None, ["steps=3", "optim.lr=2e-6"])
    save_config(cfg, tmp_path / "config.yaml")
    assert config_from_file(Cfg, tmp_path / "config.yaml") == cfg


@pytest.mark.parametrize(
    "override, match",
    [
        ("stepz=3", r"unknown key\(s\) \['stepz'\]"),
        ("optim.lrr=3", r"\['optim.lrr'\]"),
        ("steps=abc", "key 'steps' must be an integer, got 'abc'"),
        ("algo=ppo", "must be one of"),
        ("resume=3", "must be true/false"),
        ("steps", "key=value"),
    ],
)
def test_errors_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(Cfg, None, [override])


def test_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("steps: [1\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(Cfg, str(p))
    p.write_text("steps: 1\nfoo: 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown key\(s\) \['foo'\]"):
        load_config(Cfg, str(p))
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        load_config(Cfg, "nope")


def test_parse_overrides_nested():
    assert parse_overrides(["a.b=1", "a.c=x", "d=1.5"]) == {"a": {"b": 1, "c": "x"}, "d": 1.5}


def test_gpu_scale_presets_lint():
    """The presets a GPU user launches carry the memory settings the paper's scale needs (docs/design.md §11)."""
    from vampo.config import load_config
    from vampo.pipeline.post_train import PostTrainConfig
    from vampo.pipeline.pretrain_vpm import PretrainVPMConfig
    from vampo.pipeline.train_agm import TrainAGMConfig

    post = load_config(PostTrainConfig, "svd", stage="post_train")
    pre = load_config(PretrainVPMConfig, "svd", stage="pretrain_vpm")
    agm = load_config(TrainAGMConfig, "vpp", stage="train_agm")
    for cfg in (post, pre, agm):
        assert cfg.loop.mixed_precision == "bf16"
    assert post.loop.gradient_checkpointing and pre.loop.gradient_checkpointing  # the trained UNet recomputes
    assert 0 < post.grpo.tail_chunk < post.grpo.group_size * post.loop.batch_size  # the ODE tail in chunks
    assert not agm.feature_cache  # features on the fly: a CALVIN-sized cache would not fit a disk
