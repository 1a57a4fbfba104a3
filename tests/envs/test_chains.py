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


class CountingChunkedExpert:
    """K = 3 chunks: the expert's action, then two steps that only hold the gripper (the expert, a third as fast).
    One expert per env, at a fixed speed, so an env's actions depend on its own history alone (as a learned
    policy's do with per-chain noise); logs how many envs each call serves."""

    def __init__(self, scenes):
        self.experts = [ExpertController([s], speed=(1.0, 1.0)) for s in scenes]
        self.calls = []

    @staticmethod
    def _row(state, i):
        return {k: v[i : i + 1] for k, v in state.items()}

    def begin(self, state, tasks, mask):
        for i in np.flatnonzero(mask):
            self.experts[i].begin(self._row(state, i), [tasks[i]], np.ones(1, bool))

    def act(self, obs, state, mask):
        self.calls.append(int(mask.sum()))
        out = np.zeros((len(self.experts), 3, 7), np.float32)
        for i in np.flatnonzero(mask):
            a = self.experts[i].act(None, self._row(state, i), np.ones(1, bool))[0, 0]
            out[i, 0], out[i, 1:, 6] = a, a[6]
        return out


def test_holding_spent_chunks_keeps_every_chain_and_fills_the_calls(seqs):
    """hold: envs whose chunk ran out wait unstepped for the others, so the chains are the same, the calls fewer."""
    part = seqs[:8]
    runs = {}
    for hold in (False, True):
        ctrl = CountingChunkedExpert([s for s, _, _ in part])
        res = run_chains(ctrl, part, TabletopVecEnv.for_sequences(part), max_steps=360, record=3, progress=False,
                         hold=hold)  # fmt: skip
        runs[hold] = (res, ctrl.calls)
    (plain, plain_calls), (held, held_calls) = runs[False], runs[True]
    assert [(c.completed, c.steps) for c in held.chains] == [(c.completed, c.steps) for c in plain.chains]
    assert sum(c.completed for c in held.chains) > 0  # subtasks end, so chunks are dropped and envs fall out of phase
    assert len(held_calls) < len(plain_calls) and np.mean(held_calls) > np.mean(plain_calls)
    # a held video shows its own chain's steps only: its first frame, then one per step it took
    for v, c in zip(held.videos, held.chains, strict=False):
        assert len(v) == sum(c.steps) + 1
    for vh, vp, c in zip(held.videos, plain.videos, held.chains, strict=False):
        assert np.array_equal(vh, vp[: sum(c.steps) + 1])  # the same frames as without holding, to the chain's end


def test_hold_refuses_an_observer(seqs):
    with pytest.raises(ValueError, match="observer"):
        run_chains(RandomController(2), seqs[:2], TabletopVecEnv.for_sequences(seqs[:2]), progress=False, hold=True,
                   observer=lambda *a: None)  # fmt: skip


def test_a_held_env_keeps_its_state_and_the_others_step_as_in_a_full_step(seqs):
    full, part = TabletopVecEnv.for_sequences(seqs[:3]), TabletopVecEnv.for_sequences(seqs[:3])
    states = {k: np.stack([np.asarray(st[k]) for _, st, _ in seqs[:3]]) for k in ("robot_obs", "scene_obs")}
    full.reset(states=states)
    part.reset(states=states)
    a = np.tile(np.array([0.5, -0.3, 0.2, 0, 0, 0.4, -1.0], np.float32), (3, 1))
    moved = full.step(a)
    held = part.step(a, np.array([True, False, True]))
    assert np.array_equal(held["robot_obs"][[0, 2]], moved["robot_obs"][[0, 2]])
    assert np.array_equal(held["rgb_static"][[0, 2]], moved["rgb_static"][[0, 2]])
    assert np.array_equal(part.get_state()["robot_obs"][1], states["robot_obs"][1])
    with pytest.raises(ValueError, match="moving"):
        part.step(a, np.array([1, 0, 1]))
