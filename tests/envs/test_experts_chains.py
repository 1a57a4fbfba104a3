import numpy as np
import pytest

from vampo.envs.tabletop import (
    EVAL_INSTRUCTIONS,
    TASKS,
    TRAIN_INSTRUCTIONS,
    TabletopExpert,
    TaskOracle,
    eval_sequences,
    sample_chain,
    sample_start_state,
    start_state_for_task,
    symbolic_state,
)
from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.chains import apply, feasible
from vampo.envs.tabletop.physics import step
from vampo.envs.tabletop.rollout import run_expert_chains
from vampo.envs.tabletop.scene import LayoutBatch

EPISODES = 100


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(S.SCENES))
def test_every_expert_succeeds_95_percent(scene):
    """100 seeded episodes per task in this scene, all executed as one batch."""
    rng = np.random.default_rng(sorted(S.SCENES).index(scene))
    tasks = [t for t in TASKS for _ in range(EPISODES)]
    states = [start_state_for_task(t, scene, rng) for t in tasks]
    robot = np.stack([s["robot_obs"] for s in states])
    sc = np.stack([s["scene_obs"] for s in states])
    start = {"robot_obs": robot.copy(), "scene_obs": sc.copy()}
    lay = LayoutBatch([scene] * len(tasks))
    oracle = TaskOracle([scene] * len(tasks))
    expert = TabletopExpert(lay, rng=rng)
    expert.begin(start, tasks)
    success = np.zeros(len(tasks), bool)
    for _ in range(360):
        robot, sc = step(robot, sc, expert.act({"robot_obs": robot, "scene_obs": sc}), lay)
        success |= oracle.success(start, {"robot_obs": robot, "scene_obs": sc}, tasks)
        if (success | expert.done).all():
            break
    rate = success.reshape(len(TASKS), EPISODES).mean(1)
    worst = {t: float(r) for t, r in zip(TASKS, rate, strict=True) if r < 0.95}
    assert not worst, worst


@pytest.mark.parametrize("length", [5, 10])
def test_expert_chains_end_to_end(length):
    seqs = eval_sequences(40, length, ["A", "B", "C", "D"], seed=length)
    res = run_expert_chains([s[0] for s in seqs], [s[1] for s in seqs], [s[2] for s in seqs], np.random.default_rng(0))
    avg_len = np.mean([r.completed for r in res])
    # CALVIN's relative drawer/lid rule ends a subtask part-way (at 44 % of the travel), so a long chain meets
    # half-open drawers (a later place_in_drawer, or an open_drawer that needs the rest of the travel): 9.2 of 10
    assert avg_len >= (0.95 if length <= 5 else 0.9) * length, avg_len


def test_chain_sampler_is_seeded_and_feasible():
    a = eval_sequences(30, 5, "D", seed=7)
    b = eval_sequences(30, 5, "D", seed=7)
    assert [x[2] for x in a] == [x[2] for x in b]
    assert [x[2] for x in a] != [x[2] for x in eval_sequences(30, 5, "D", seed=8)]
    for scene, state, chain in a:
        assert len(chain) == 5 and len(set(chain)) == 5
        st = symbolic_state(state, scene)
        for task in chain:
            assert feasible(st, task), (chain, task)
            st = apply(st, task, scene)


def test_chain_conditions_on_state():
    st = sample_start_state("A", np.random.default_rng(0))
    st["scene_obs"][S.DRAWER] = S.DRAWER_MAX
    sym = symbolic_state(st, "A")
    assert not feasible(sym, "open_drawer") and feasible(sym, "close_drawer")
    assert not feasible(sym, "place_in_drawer")  # nothing held
    rng = np.random.default_rng(1)
    for _ in range(20):
        chain = sample_chain(st, "A", 10, rng)
        assert chain is not None and len(chain) == 10
        assert chain.index("close_drawer") < chain.index("open_drawer") if "open_drawer" in chain else True


def test_instructions_disjoint_and_paraphrased():
    for t in TASKS:
        assert len(TRAIN_INSTRUCTIONS[t]) >= 3 and len(EVAL_INSTRUCTIONS[t]) >= 2
        assert not set(TRAIN_INSTRUCTIONS[t]) & set(EVAL_INSTRUCTIONS[t])
    everything = [s for t in TASKS for s in TRAIN_INSTRUCTIONS[t] + EVAL_INSTRUCTIONS[t]]
    assert len(everything) == len(set(everything))  # no sentence names two tasks
