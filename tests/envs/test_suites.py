"""Task suites of the tabletop (`env.suite`): chains drawn from a subset of the tasks."""

import numpy as np
import pytest

from vampo.envs.tabletop.chains import apply, eval_sequences, feasible, symbolic_state
from vampo.envs.tabletop.environment import TabletopEval
from vampo.envs.tabletop.generate import TabletopGenerate
from vampo.envs.tabletop.rollout import run_expert_chains
from vampo.envs.tabletop.tasks import SUITES, TASKS, suite_tasks


def test_suites():
    assert suite_tasks("all") == TASKS
    assert set(suite_tasks("fixtures")) == {
        "open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
        "turn_on_led", "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb",
    }  # fmt: skip
    with pytest.raises(ValueError, match="unknown suite 'blocks'"):
        suite_tasks("blocks")


@pytest.mark.parametrize("length", [5, 10])
def test_fixture_chains_are_feasible_and_from_the_suite(length):
    seqs = eval_sequences(24, length, ["A", "B", "C", "D"], seed=3, suite="fixtures")
    assert [s for s, _, _ in seqs[:4]] == ["A", "B", "C", "D"]  # scenes take turns: a batch mixes them
    for scene, state, chain in seqs:
        assert len(chain) == length and set(chain) <= set(SUITES["fixtures"])
        if length <= len(SUITES["fixtures"]):
            assert len(set(chain)) == length  # no repeats while the suite has enough tasks (CALVIN)
        st = symbolic_state(state, scene)
        for task in chain:
            assert feasible(st, task), (chain, task)
            st = apply(st, task, scene)


def test_the_default_suite_keeps_the_chains():
    a, b = eval_sequences(12, 5, "D", seed=0), eval_sequences(12, 5, "D", seed=0, suite="all")
    assert [x[2] for x in a] == [x[2] for x in b]
    assert all(np.array_equal(x[1]["scene_obs"], y[1]["scene_obs"]) for x, y in zip(a, b, strict=True))
    # the first chains of the evaluation list as the sampler drew them before suites existed (3d8ed29)
    assert [x[2] for x in a[:4]] == [
        ("turn_off_lightbulb", "close_drawer", "turn_off_led", "rotate_red_block_right", "lift_blue_block_slider"),
        ("push_pink_block_left", "close_drawer", "open_drawer", "turn_off_led", "push_red_block_left"),
        ("move_slider_left", "move_slider_right", "lift_blue_block_slider", "stack_block", "lift_pink_block_slider"),
        ("rotate_pink_block_right", "move_slider_right", "turn_off_lightbulb", "lift_pink_block_table",
         "place_in_slider"),
    ]  # fmt: skip


def test_experts_finish_fixture_chains():
    seqs = eval_sequences(40, 5, ["A", "B", "C", "D"], seed=1, suite="fixtures")
    res = run_expert_chains([s[0] for s in seqs], [s[1] for s in seqs], [s[2] for s in seqs], np.random.default_rng(0))
    assert np.mean([r.completed for r in res]) >= 4.75


def test_unknown_suite_names_the_key():
    with pytest.raises(ValueError, match="env.suite"):
        TabletopEval(suite="blocks").validate()
    with pytest.raises(ValueError, match="suite"):
        TabletopGenerate(suite="blocks").validate()


def test_markovian_experts_keep_full_speed_and_the_random_stream():
    from vampo.envs.tabletop.experts import TabletopExpert

    seqs = eval_sequences(4, 1, "A", seed=0, suite="fixtures")
    state = {k: np.stack([s[1][k] for s in seqs]) for k in ("robot_obs", "scene_obs")}
    tasks = [s[2][0] for s in seqs]
    varied = TabletopExpert(["A"] * 4, rng=np.random.default_rng(0))
    fixed = TabletopExpert(["A"] * 4, rng=np.random.default_rng(0), speed=(1.0, 1.0))
    varied.begin(state, tasks)
    fixed.begin(state, tasks)
    assert (fixed.speed == 1.0).all() and (varied.speed < 1.0).all()
    assert varied.rng.random() == fixed.rng.random()  # the same draws were taken: nothing else changes
    with pytest.raises(ValueError, match="expert_speed"):
        TabletopGenerate(expert_speed=[0.5]).validate()
    with pytest.raises(ValueError, match="speed range"):
        TabletopExpert("A", speed=(0.0, 1.0))


def test_paraphrases_train_tells_the_policy_a_training_sentence():
    """`env.paraphrases=train` (a diagnostic) hands the policy a training paraphrase instead of the unseen one."""
    from vampo.envs.tabletop.environment import ENV
    from vampo.envs.tabletop.instructions import instructions

    told: dict[str, list[str]] = {}

    class Idle:
        def __init__(self, n, instruction, split):
            self.n, self.instruction, self.split = n, instruction, split

        def begin(self, state, tasks, mask):
            told.setdefault(self.split, []).extend(self.instruction(tasks[i]) for i in np.flatnonzero(mask))

        def act(self, obs, state, mask):
            return np.zeros((self.n, 1, 7), np.float32)

    for split in ("eval", "train"):
        settings = TabletopEval(num_chains=2, chain_len=1, max_steps=2, suite="fixtures", paraphrases=split)
        ENV.evaluate(settings, lambda n, instruction, first=0, split=split: Idle(n, instruction, split), seed=0,
                     progress=False)  # fmt: skip
        tasks = [s[2][0] for s in eval_sequences(2, 1, ["D"], seed=0, suite="fixtures")]
        assert told[split] == [instructions(t, split)[0] for t in tasks]
        assert ENV.start_observations(settings, 2)[1] == told[split]
    assert told["eval"] != told["train"]
    with pytest.raises(ValueError, match="env.paraphrases must be 'train' or 'eval', got 'test'"):
        TabletopEval(paraphrases="test").validate()
