"""vampo's implementation of CALVIN's evaluation chains and start states (numpy only; no CALVIN needed)."""

import numpy as np
import pytest

from vampo.envs.calvin import sequences as S
from vampo.envs.calvin._chain_table import CHAINS_PER_STATE, decode

# The first and the last of CALVIN's 1000 evaluation chains, as CALVIN's `get_sequences(1000)` lists them
# (calvin_agent/evaluation/multistep_sequences.py; the same list is shipped as eval_sequences.json by projects that
# evaluate on CALVIN).
FIRST = (
    {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left", "blue_block": "table",
     "pink_block": "slider_right", "grasped": 0},
    ("rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider", "turn_off_lightbulb"),
)  # fmt: skip
SECOND = ("turn_off_led", "push_into_drawer", "lift_blue_block_drawer", "place_in_slider", "close_drawer")
LAST = (
    {"led": 1, "lightbulb": 0, "slider": "left", "drawer": "closed", "red_block": "slider_right",
     "blue_block": "slider_left", "pink_block": "table", "grasped": 0},
    ("move_slider_right", "turn_on_lightbulb", "push_pink_block_left", "open_drawer", "push_into_drawer"),
)  # fmt: skip


def _state(**change):
    base = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
            "blue_block": "table", "pink_block": "slider_left", "grasped": 0}  # fmt: skip
    return {**base, **change}


def test_calvins_1000_chains_start_and_end_as_calvin_lists_them():
    chains = S.calvin_chains(1000)
    assert len(chains) == 1000
    assert chains[0] == FIRST and chains[1][1] == SECOND and chains[-1] == LAST
    assert all(S.valid_calvin_chain(state, chain) for state, chain in chains)
    # 1000 over 192 start states: 40 states give 6 chains, the other 152 give 5
    counts = {}
    for state, _ in chains:
        key = tuple(state.values())
        counts[key] = counts.get(key, 0) + 1
    assert len(S.initial_conditions()) == 192 and sorted(counts.values()) == [5] * 152 + [6] * 40
    assert S.calvin_chains(10) != chains[:10]  # a shorter list is a different draw (as in CALVIN), not a prefix


@pytest.mark.parametrize("i", [0, 57, 191])
def test_the_precomputed_table_is_the_draw(i):
    assert decode(i) == S.draw_state_chains(i, CHAINS_PER_STATE)


def test_task_rules():
    s = _state()
    assert S.successors(s, "lift_pink_block_slider") == [{**s, "pink_block": "grasped", "grasped": 1}]
    assert S.successors({**s, "slider": "left"}, "lift_pink_block_slider") == []  # the door covers it
    assert S.successors(s, "push_into_drawer") == []  # the drawer is closed
    opened = {**s, "drawer": "open", "blue_block": "slider_right"}
    assert S.successors(opened, "push_into_drawer") == [{**opened, "red_block": "drawer"}]
    held = S.successors(s, "lift_red_block_table")[0]
    assert S.successors(held, "place_in_slider") == [{**held, "red_block": "slider_right", "grasped": 0}]
    assert S.successors(held, "open_drawer") == []  # nothing but placing or stacking with a block in the hand
    assert len(S.successors(held, "stack_block")) == 1
    assert S.successors(s, "turn_off_led") == [] and S.successors(s, "turn_on_led")[0]["led"] == 1
    assert S.task_category("rotate_red_block_left") == S.task_category("push_blue_block_right")
    assert S.task_category("lift_red_block_table") != S.task_category("lift_red_block_slider")
    with pytest.raises(ValueError, match="unknown CALVIN task"):
        S.successors(s, "open_the_window")


def test_fnv1_32_is_pyhash():
    assert S.fnv1_32_bytes(b"hello world") == 2805756500  # pyhash's README: fnv1_32()('hello world')
    assert S.fnv1_32("ab") == S.fnv1_32_bytes(b"a\x00b\x00")  # a str is hashed as UTF-16-LE


def test_initial_state_follows_the_condition():
    robot, scene = S.initial_state(FIRST[0])
    np.testing.assert_array_equal(robot, S.EVAL_ROBOT_OBS)
    assert scene.shape == (24,) and scene[0] == 0.28 and scene[1] == 0.22 and scene[3] == 0.088
    assert scene[4] == 1 and scene[5] == 1
    np.testing.assert_allclose(scene[6:9], [-0.240851662, 0.0924044687, 0.460990009])  # red: left compartment
    np.testing.assert_allclose(scene[18:21], [0.070341633, 0.0924044687, 0.460990009])  # pink: right one
    assert scene[13] == pytest.approx(-0.12, abs=1e-4)  # blue on one of the two table spots
    lo, hi = S._YAW_RANGE
    assert all(lo <= scene[k] <= hi for k in (11, 17, 23))
    np.testing.assert_array_equal(S.initial_state(FIRST[0])[1], scene)  # seeded by the condition: the same
    two = _state(pink_block="table")
    _, s2 = S.initial_state(two)
    assert {round(s2[6], 3), round(s2[18], 3)} == {0.05, 0.23}  # two table blocks take both spots
    with pytest.raises(ValueError, match="lacks"):
        S.initial_state({"led": 0})


def test_long_chains_are_valid_and_seeded():
    chains = S.long_chains(20, 10, seed=1)
    assert len(chains) == 20 and chains == S.long_chains(20, 10, seed=1) and chains != S.long_chains(20, 10, seed=2)
    for state, chain in chains:
        assert len(chain) == 10 and len(set(chain)) == 10 and S.chain_end(state, chain) is not None
        cats = [S.task_category(t) for t in chain]
        assert all(a != b for a, b in zip(cats, cats[1:], strict=False))


def test_place_in_scene_keeps_each_blocks_surface():
    _, scene = S.initial_state(FIRST[0])
    d = {k: [[*lo, 0.46], [*hi, 0.46]] for k, (lo, hi) in S.D_SURFACES.items()}
    np.testing.assert_allclose(S.place_in_scene(scene, d), scene)  # scene D: unchanged
    b = {"table": [[-0.35, -0.15, 0.46], [0.15, -0.03, 0.46]], "slider_left": [[-0.12, 0.05, 0.46], [0.06, 0.12, 0.46]],
         "slider_right": [[0.15, 0.05, 0.46], [0.33, 0.12, 0.46]]}  # calvin_scene_B.yaml  # fmt: skip
    moved = S.place_in_scene(scene, b)
    assert -0.12 < moved[6] < 0.06 and 0.15 < moved[18] < 0.33 and -0.35 < moved[12] < 0.15
    np.testing.assert_array_equal(np.delete(moved, [6, 12, 18]), np.delete(scene, [6, 12, 18]))
    # scene A lists its blocks pink, blue, red: each pose moves to that block's own slot
    reordered = S.place_in_scene(scene, d, order=("pink_block", "blue_block", "red_block"))
    np.testing.assert_array_equal(reordered[6:12], scene[18:24])
    np.testing.assert_array_equal(reordered[18:24], scene[6:12])
    np.testing.assert_array_equal(reordered[:6], scene[:6])


def test_conditions_for_a_task_let_it_start():
    conds = S.conditions_for("move_slider_right", 5, seed=0)
    assert len(conds) == 5 and all(c["slider"] == "left" for c in conds)
    with pytest.raises(ValueError, match="cannot start"):
        S.conditions_for("place_in_drawer", 1)
