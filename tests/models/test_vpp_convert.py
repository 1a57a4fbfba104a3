"""`vampo convert vpp`: a VPP release in its own layout → a policy folder that reproduces VPP's heads exactly."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest
import torch

from vampo.models import VideoActionPolicy, VideoPredictionModel
from vampo.models.presets import SVD_VPM
from vampo.models.vpp import tokenize
from vampo.models.vpp.checkpoint import load_vpp_checkpoint
from vampo.models.vpp.convert import convert_vpp_checkpoint
from vpp_reference import TOL, ref_encode_text, ref_gc_denoiser_forward, ref_video_former, rel_err_per_sample
from vpp_release import AGM_HEADS, FRAMES, VF_DEPTH, VF_DIM_HEAD, VF_HEADS, vpp_args, write_vpp_release

VF, AGM, GOAL = "Video_Former.", "model.inner_model.", "language_goal.clip_rn50."


def _part(state, prefix):
    return {k[len(prefix) :]: v.float() for k, v in state.items() if k.startswith(prefix)}


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_vpp_release(tmp_path_factory.mktemp("vpp") / "release")


@pytest.fixture(scope="module")
def converted(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("conv") / "policy"
    convert_vpp_checkpoint(release.policy, release.svd, release.clip, out)
    return out


def test_the_folder_loads_alone_and_accounts_for_every_key(release, converted):
    policy = VideoActionPolicy.from_pretrained(converted)  # no other argument: CLIP text, tokenizer, goal inside
    assert policy.cfg.video_former.arch == policy.cfg.agm.arch == "vpp" and policy.cfg.goal == "openai_clip"
    rec = json.loads((converted / "conversion.json").read_text())
    assert rec["dropped"] == sorted(
        [AGM + k for k in ("pos_emb", "goal_emb.0.weight", "goal_emb.0.bias", "goal_emb.2.weight", "goal_emb.2.bias",
                           "proprio_emb.0.weight", "proprio_emb.0.bias", "proprio_emb.2.weight", "proprio_emb.2.bias")]
        + [GOAL + k for k in ("visual.conv1.weight", "visual.proj", "logit_scale")]
        + ["TVP_encoder.text_encoder.text_model.embeddings.position_ids"]
    )  # fmt: skip
    assert sum(rec["mapped"].values()) + len(rec["dropped"]) == len(release.state)
    assert rec["args"]["model"]["Former_heads"] == VF_HEADS  # the DictConfig, read as plain data
    # the HF CLIP text model is the checkpoint's TVP_encoder.text_encoder, not merely clip/'s weights
    te = policy.vpm.text_encoder.model.state_dict()
    assert all(torch.equal(te[k], v) for k, v in _part(release.state, "TVP_encoder.text_encoder.").items() if k in te)


def test_video_former_is_vpps_video_former_3d(release, converted):
    policy = VideoActionPolicy.from_pretrained(converted)
    x = torch.randn(2, FRAMES, 2 * 256, 96, generator=torch.Generator().manual_seed(0))  # both cameras, 256 each
    with torch.no_grad():
        ours = policy.video_former(x)
    ref = ref_video_former(_part(release.state, VF), x, VF_DEPTH, VF_HEADS, VF_DIM_HEAD)
    assert max(rel_err_per_sample(ours, ref)) <= TOL


def test_agm_denoise_is_vpps_gc_denoiser(release, converted):
    policy = VideoActionPolicy.from_pretrained(converted)
    g = torch.Generator().manual_seed(1)
    sigma = torch.tensor([0.001, 0.05, 1.0, 80.0])
    tokens, actions = torch.randn(4, 32, 32, generator=g), torch.randn(4, 10, 7, generator=g)
    goal = torch.randn(4, 1, 48, generator=g)
    with torch.no_grad():
        ours = policy.agm.denoise(tokens, actions, goal, sigma)
    ref = ref_gc_denoiser_forward(_part(release.state, AGM), tokens, actions, goal, sigma, AGM_HEADS)
    assert max(rel_err_per_sample(ours, ref)) <= TOL


def test_goal_is_openai_clip_encode_text_of_the_instruction(release, converted):
    policy = VideoActionPolicy.from_pretrained(converted)
    texts = ["open the drawer", "push the blue block"]
    _, goal = policy.text(texts)
    ids = tokenize(policy.text_encoder.tokenizer, texts, 77)
    ref = ref_encode_text(_part(release.state, GOAL), ids)
    assert goal.shape == (2, 48) and max(rel_err_per_sample(goal, ref)) <= TOL


def test_svds_released_sizes_give_vpps_256_px_and_32_latents(release, converted):
    unet_cfg = json.loads((release.svd / "unet" / "config.json").read_text())
    vae_cfg = json.loads((release.svd / "vae" / "config.json").read_text())
    assert (unet_cfg["sample_size"], unet_cfg["num_frames"], vae_cfg["sample_size"]) == (96, 25, 768)
    plain = VideoPredictionModel.from_pretrained(release.svd, cond=replace(SVD_VPM.cond, text_dim=32))  # tiny CLIP
    for vpm in (VideoActionPolicy.from_pretrained(converted).vpm, plain):
        assert (vpm.cfg.cond.image_size, vpm.cfg.latent_size, vpm.cfg.cond.num_frames) == (256, 32, 16)
        assert vpm.latent_shape() == (16, 4, 32, 32) and vpm.cfg.feature_size == 16
        c = vpm.cfg.cond
        assert (c.fps_id, c.motion_bucket_id, c.noise_aug_strength, c.feature_resize) == (4, 127, 0.0, "nearest")


def test_predict_actions_from_pixels(converted):
    policy = VideoActionPolicy.from_pretrained(converted)
    obs = {"rgb_static": torch.randint(0, 255, (1, 200, 200, 3), dtype=torch.uint8).numpy(),
           "rgb_gripper": torch.randint(0, 255, (1, 84, 84, 3), dtype=torch.uint8).numpy()}  # fmt: skip
    first = policy.encode_observation(obs)
    assert [tuple(z.shape) for z in first] == [(1, 4, 32, 32)] * 2  # 256² frames, not the VAE's 768
    a = policy.predict_actions(obs, ["open the drawer"], torch.Generator().manual_seed(0))
    assert a.shape == (1, 10, 7) and torch.isfinite(a).all()


def _bad(tmp_path, release, edit):
    """Write a modified copy of last.pt; return its path."""
    obj = torch.load(release.policy, weights_only=False)
    edit(obj["model"])
    path = tmp_path / "bad.pt"
    torch.save({"model": obj["model"], "args": vpp_args()}, path)
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda s: s.__setitem__("model.extra_head.weight", torch.zeros(2)), r"unexpected key\(s\) model\.extra_head"),
        (lambda s: s.pop(VF + "norm.weight"), r"missing keys: norm\.weight"),
        (lambda s: s.__setitem__(VF + "goal_emb.0.weight", torch.zeros(64, 128)),
         r"Video_Former\.goal_emb\.0\.weight reads 128-channel features, but the UNet .* gives 96"),
        (lambda s: s.__setitem__(AGM + "tok_emb.weight", torch.zeros(32, 40)), r"tok_emb\.weight reads 40-wide"),
    ],
    ids=["unexpected-key", "missing-key", "wrong-width", "agm-width"],
)  # fmt: skip
def test_bad_checkpoints_name_the_key_and_write_nothing(tmp_path, release, edit, match):
    bad = _bad(tmp_path, release, edit)
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=match):
        convert_vpp_checkpoint(bad, release.svd, release.clip, out)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]


def test_truncated_and_code_running_files_are_refused(tmp_path, release):
    data = release.policy.read_bytes()
    (tmp_path / "torn.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"torn\.pt: not a torch\.save zip archive"):
        convert_vpp_checkpoint(tmp_path / "torn.pt", release.svd, release.clip, tmp_path / "out")

    class Payload:
        def __reduce__(self):
            return (shutil.rmtree, (str(tmp_path / "victim"),))

    (tmp_path / "victim").mkdir()
    torch.save({"model": {}, "args": Payload()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match=r"evil\.pt: refused to unpickle .*nothing was executed.*rmtree"):
        load_vpp_checkpoint(tmp_path / "evil.pt")
    assert (tmp_path / "victim").is_dir() and not (tmp_path / "out").exists()


def test_an_existing_output_is_never_overwritten(tmp_path, release):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not empty"):
        convert_vpp_checkpoint(release.policy, release.svd, release.clip, tmp_path / "out")
    assert (tmp_path / "out" / "mine.txt").read_text() == "keep"
