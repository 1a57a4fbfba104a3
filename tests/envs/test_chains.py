import numpy as np
import pytest

from vampo.envs.chains import run_chains
from vampo.envs.protocol import RandomController
from vampo.envs.tabletop.chains import eval_sequences
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.experts import ExpertController


@pytest.fixture(scope="module")
def seqs():
    return eval_sequences(24, length=5, scenes="D", seed=0)


def test_expert_through_the_protocol_scores_close_to_n(seqs):
    env = TabletopVecEnv.for_sequences(seqs)
    res = run_chains(ExpertController([s for s, _, _ in seqs]), seqs, env, progress=False)
    s = res.summary
    assert s["avg_len"] == pytest.approx(sum(s["success_in_a_row"]))
    assert s["avg_len"] >= 4.5
    assert all(a >= b for a, b in zip(s["success_in_a_row"], s["success_in_a_row"][1:], strict=False))
    # a chain attempts subtasks up to and including its first failure
    assert sum(t["attempts"] for t in res.per_task.values()) == sum(min(c.completed + 1, 5) for c in res.chains)
    # results.json keeps each attempted subtask's steps: a success inside the budget, a failure exactly at it
    for c, j in zip(res.chains, res.to_json()["chains"], strict=True):
        assert j["steps"] == c.steps and len(c.steps) == min(c.completed + 1, 5)
        assert all(0 < t < 360 for t in c.steps[: c.completed]) and all(t == 360 for t in c.steps[c.completed :])


def test_random_policy_scores_near_zero(seqs):
    res = run_chains(RandomController(len(seqs)), seqs, TabletopVecEnv.for_sequences(seqs), max_steps=120,
                     progress=False)  # fmt: skip
    assert res.summary["avg_len"] <= 0.1
    assert all(c.steps[0] == 120 for c in res.chains if c.completed == 0)


class ChunkedExpert(ExpertController):
    """K = 4 chunks built by stepping a copy of the expert forward open-loop — exercises the queue."""

    def act(self, obs, state, mask):
        return np.repeat(self.expert.act(state)[:, None, :], 4, axis=1)


def test_chunks_are_executed_and_videos_recorded(seqs):
    env = TabletopVecEnv.for_sequences(seqs[:4])
    res = run_chains(ChunkedExpert([s for s, _, _ in seqs[:4]]), seqs[:4], env, record=2, progress=False)
    assert len(res.videos) == 2 and res.videos[0].ndim == 4 and res.videos[0].dtype == np.uint8
    assert res.summary["num_chains"] == 4
    js = res.to_json()
    assert set(js) >= {"success_in_a_row", "avg_len", "per_task", "chains"}


def test_observer_sees_every_executed_action_then_the_final_frame(seqs):
    calls = []
    res = run_chains(
        RandomController(3, seed=1),
        seqs[:3],
        TabletopVecEnv.for_sequences(seqs[:3]),
        max_steps=20,
        progress=False,
        observer=lambda obs, state, a: calls.append((obs["robot_obs"].copy(), state["robot_obs"].copy(), a)),
    )
    steps = max(sum(c.steps) for c in res.chains)  # the loop runs until the longest chain ends
    assert len(calls) == steps + 1 and calls[-1][2] is None
    assert all(a.shape == (3, 7) for _, _, a in calls[:-1])
    assert np.allclose(calls[0][0], calls[0][1], atol=1e-6)  # the state the controller saw is the observed one
    # the step after an action starts from a state the action moved
    assert not np.allclose(calls[1][1], calls[0][1])
