import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from calvin_fixtures import fake_episode
from vampo.data.calvin import FRAME_SPEC, CalvinWindows, CalvinWriter, frame_path, load_annotations, load_episodes
from vampo.data.check import DataCheckError, check_split
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.generate import TabletopGenerate, generate_split


class HashEncoder:
    """Deterministic stand-in for the sentence encoder (the real one is tested in test_text.py)."""

    dim = 384

    def encode(self, texts):
        out = [np.random.default_rng(int(hashlib.md5(t.encode()).hexdigest()[:8], 16)).normal(size=384) for t in texts]
        return np.asarray(out, np.float32).reshape(-1, 384)


@pytest.fixture
def split(tmp_path):
    rng = np.random.default_rng(0)
    w = CalvinWriter(tmp_path / "training")
    eps = [fake_episode(12, rng), fake_episode(9, rng)]
    w.add_episode(eps[0], [(0, 6, "open the drawer", "open_drawer"), (6, 11, "turn on the led", "turn_on_led")], "A")
    w.add_episode(eps[1], [(0, 8, "push the red block to the left", "push_red_block_left")], "B")
    w.flush(HashEncoder())
    return tmp_path / "training", eps


def test_layout_files(split):
    d, _ = split
    assert load_episodes(d).tolist() == [[0, 11], [12, 20]]
    assert frame_path(d, 20).name == "episode_0000020.npz"
    raw = np.load(d / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert raw["language"]["emb"].shape == (3, 1, 384)
    assert raw["info"]["indx"] == [(0, 6), (6, 11), (12, 20)]
    assert raw["language"]["task"] == ["open_drawer", "turn_on_led", "push_red_block_left"]


def test_windows_return_what_was_written(split):
    d, eps = split
    ds = CalvinWindows(d, num_frames=3, frame_stride=2, action_chunk=4)
    # annotation [0, 6]: t <= 6 - max(4, 3) = 2 -> 3; [6, 11]: t <= 7 -> 2; [12, 20]: t <= 16 -> 5
    assert len(ds) == 3 + 2 + 5
    item = ds[4]  # second annotation, t = 7
    assert item["frame"] == 7 and item["episode"] == 0
    assert item["lang"] == "turn on the led" and item["task"] == "turn_on_led"
    np.testing.assert_array_equal(item["rgb_static"].numpy(), eps[0]["rgb_static"][[7, 9, 11]])
    np.testing.assert_array_equal(item["rgb_gripper"].numpy(), eps[0]["rgb_gripper"][[7, 9, 11]])
    np.testing.assert_allclose(item["actions"].numpy(), eps[0]["rel_actions"][7:11].astype(np.float32))
    np.testing.assert_allclose(item["robot_obs"].numpy(), eps[0]["robot_obs"][7].astype(np.float32))
    np.testing.assert_allclose(item["lang_emb"].numpy(), HashEncoder().encode(["turn on the led"])[0])
    last = ds[len(ds) - 1]
    assert last["frame"] == 16 and last["episode"] == 1
    np.testing.assert_array_equal(last["rgb_static"].numpy(), eps[1]["rgb_static"][[4, 6, 8]])
    assert len(CalvinWindows(d, 2, 1, 1, annotated_only=False)) == 11 + 8


def test_padded_windows_start_at_every_frame_and_hold_the_last_one(split):
    d, eps = split
    ds = CalvinWindows(d, num_frames=3, frame_stride=2, action_chunk=4, pad_end=True)
    assert len(ds) == 7 + 6 + 9  # every frame of [0, 6], [6, 11], [12, 20]
    item = ds[7 + 4]  # second annotation, t = 10: frames 10, 12→11, 14→11; actions 10, 11, 11, 11
    assert item["frame"] == 10 and item["task"] == "turn_on_led"
    np.testing.assert_array_equal(item["rgb_static"].numpy(), eps[0]["rgb_static"][[10, 11, 11]])
    np.testing.assert_array_equal(item["rgb_gripper"].numpy(), eps[0]["rgb_gripper"][[10, 11, 11]])
    np.testing.assert_allclose(item["actions"].numpy(), eps[0]["rel_actions"][[10, 11, 11, 11]].astype(np.float32))
    np.testing.assert_allclose(item["robot_obs"].numpy(), eps[0]["robot_obs"][10].astype(np.float32))
    # a window that fits is the unpadded window
    plain = CalvinWindows(d, num_frames=3, frame_stride=2, action_chunk=4)
    np.testing.assert_array_equal(ds[7 + 1]["rgb_static"].numpy(), plain[4]["rgb_static"].numpy())  # t = 7


def test_check_summary(split):
    d, _ = split
    s = check_split(d)
    assert (s["episodes"], s["frames"], s["annotations"], s["tasks"]) == (2, 21, 3, 3)
    assert s["rgb_static"] == [64, 64, 3] and s["emb_dim"] == 384
    assert set(s["frame_keys"]) == set(FRAME_SPEC) and s["frame_keys"]["robot_obs"][0] == [15]


def test_check_names_a_frame_whose_keys_differ(split):
    d, _ = split
    _rewrite(frame_path(d, 9), rgb_tactile=np.zeros((160, 120, 6), np.uint8))  # a key the other frames lack
    with pytest.raises(DataCheckError, match=r"episode_0000009\.npz: keys \['rgb_tactile'\] differ"):
        check_split(d)
    _rewrite(frame_path(d, 9), actions=np.zeros(7, np.float16))  # another dtype than the first frame's
    with pytest.raises(DataCheckError, match=r"episode_0000009\.npz: keys \['actions', 'rgb_tactile'\] differ"):
        check_split(d)


def test_check_accepts_calvin_frame_sizes(tmp_path):
    w = CalvinWriter(tmp_path / "validation")
    ep = fake_episode(3, np.random.default_rng(1), (200, 200), (84, 84))
    w.add_episode(ep, [(0, 2, "lift", "lift_red_block_table")])
    w.flush(HashEncoder())
    s = check_split(tmp_path / "validation")
    assert s["rgb_static"] == [200, 200, 3] and s["rgb_gripper"] == [84, 84, 3]


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrs = {k: z[k] for k in z.files}
    arrs.update(changes)
    np.savez_compressed(path, **arrs)


def test_check_missing_frame(split):
    d, _ = split
    frame_path(d, 5).unlink()
    with pytest.raises(DataCheckError, match=r"episode_0000005\.npz: missing frame file"):
        check_split(d)


def test_check_truncated_npz(split):
    d, _ = split
    p = frame_path(d, 3)
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(DataCheckError, match=r"episode_0000003\.npz: unreadable or truncated"):
        check_split(d)


def test_check_wrong_shape_and_dtype(split):
    d, _ = split
    _rewrite(frame_path(d, 7), robot_obs=np.zeros(14))
    with pytest.raises(DataCheckError, match=r"episode_0000007\.npz: key 'robot_obs' has shape \(14,\)"):
        check_split(d)
    _rewrite(frame_path(d, 7), robot_obs=np.zeros(15), rgb_static=np.zeros((64, 64, 3), np.float32))
    with pytest.raises(DataCheckError, match=r"episode_0000007\.npz: key 'rgb_static' has dtype float32"):
        check_split(d)
    _rewrite(frame_path(d, 7), rgb_static=np.zeros((60, 64, 3), np.uint8))
    with pytest.raises(DataCheckError, match=r"episode_0000007\.npz: key 'rgb_static' has size \(60, 64\)"):
        check_split(d)


def test_check_missing_key(split):
    d, _ = split
    with np.load(frame_path(d, 2)) as z:
        arrs = {k: z[k] for k in z.files if k != "scene_obs"}
    np.savez(frame_path(d, 2), **arrs)
    with pytest.raises(DataCheckError, match=r"episode_0000002\.npz: missing key 'scene_obs'"):
        check_split(d)


def test_check_annotation_outside_episodes(split):
    d, _ = split
    p = d / "lang_annotations" / "auto_lang_ann.npy"
    raw = np.load(p, allow_pickle=True).item()
    raw["info"]["indx"][1] = (6, 14)  # crosses from episode 0 into episode 1
    np.save(p, np.array(raw, dtype=object), allow_pickle=True)
    with pytest.raises(DataCheckError, match=r"auto_lang_ann\.npy: annotation 1 .* outside every episode"):
        check_split(d)


def test_check_not_a_split(tmp_path):
    with pytest.raises(FileNotFoundError, match="ep_start_end_ids.npy"):
        check_split(tmp_path)


def test_generate_then_check_round_trip(tmp_path):
    cfg = TabletopGenerate(scenes=["A", "D"], episodes=3, chain_len=2, batch=3, seed=1, image_size=64, gripper_size=32)
    summary = generate_split(tmp_path, cfg, encoder=HashEncoder(), progress=False)
    d = tmp_path / "training"
    s = check_split(d)
    assert s == summary and s["episodes"] == 3 and s["annotations"] == 6
    eps = load_episodes(d)
    ann = load_annotations(d)
    # every annotation lies in its episode; annotations of one episode chain up frame by frame
    for (a, b), task, text in zip(ann["indx"], ann["task"], ann["ann"], strict=True):
        assert any(s0 <= a <= b <= s1 for s0, s1 in eps)
        assert text in __import__("vampo.envs.tabletop", fromlist=["x"]).TRAIN_INSTRUCTIONS[task]
    ds = CalvinWindows(d, num_frames=2, frame_stride=3, action_chunk=5)
    item = ds[0]
    with np.load(frame_path(d, item["frame"])) as z:
        np.testing.assert_array_equal(item["rgb_static"][0].numpy(), z["rgb_static"])
        np.testing.assert_allclose(item["actions"][0].numpy(), z["rel_actions"].astype(np.float32))
    assert item["task"] == ann["task"][0]
    # a policy is evaluated on what it was trained on: the evaluation env (closed loop's default) renders a
    # recorded state exactly as the recording did, both cameras (the gripper view once differed by resampling)
    st = json.loads((d / "generation_state.json").read_text())
    frames = [f for s0, s1 in st["episodes"] for f in (s0, (s0 + s1) // 2, s1)]
    scenes = [sc for sc in st["scenes"] for _ in range(3)]
    rec = [dict(np.load(frame_path(d, f))) for f in frames]
    env = TabletopVecEnv(len(frames), scenes, cfg.image_size, cfg.gripper_size)
    obs = env.reset(states={k: np.stack([r[k] for r in rec]) for k in ("robot_obs", "scene_obs")})
    for cam in ("rgb_static", "rgb_gripper"):
        np.testing.assert_array_equal(obs[cam], np.stack([r[cam] for r in rec]), err_msg=cam)
    # the same config and seed writes the same data
    generate_split(tmp_path / "again", cfg, encoder=HashEncoder(), progress=False)
    with np.load(frame_path(d, 17)) as a, np.load(frame_path(tmp_path / "again" / "training", 17)) as b:
        np.testing.assert_array_equal(a["rgb_static"], b["rgb_static"])
    with pytest.raises(ValueError, match="already holds a finished 'generate' run; pass --resume"):
        generate_split(tmp_path, cfg, encoder=HashEncoder(), progress=False)
    # --overwrite replaces only what `vampo data generate` wrote, never someone else's folder
    (tmp_path / "mine" / "training").mkdir(parents=True)
    (tmp_path / "mine" / "training" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="replaces only a split written by"):
        generate_split(tmp_path / "mine", cfg, encoder=HashEncoder(), progress=False, overwrite=True)
    assert (tmp_path / "mine" / "training" / "notes.txt").read_text() == "keep me"


def test_cli_check_reports_the_broken_file(split):
    d, _ = split
    ok = subprocess.run([sys.executable, "-m", "vampo", "data", "check", str(d)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout.strip().splitlines()[-1])["episodes"] == 2
    frame_path(d, 15).unlink()
    bad = subprocess.run([sys.executable, "-m", "vampo", "data", "check", str(d)], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "vampo data: error:" in bad.stderr and "episode_0000015.npz: missing frame file" in bad.stderr
