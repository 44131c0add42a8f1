"""Chunk execution wrappers and observation history (adapters/common.py), driven through the real runner."""
import numpy as np
import pytest

from vla_bench.adapters.common import (
    ActionQueue, ObservationHistory, OpenLoopChunks, TemporalEnsemble, wrap_chunking,
)
from vla_bench.policy import BasePolicy
from vla_bench.episode import Job, run_episode
from vla_bench.suite import EnvConfig
from vla_bench.testing import ToyExpert, ToySuite
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

SPEC = ActionSpec(dim=2, low=(-1, -1), high=(1, 1))
EP = EpisodeSpec(suite="t", split="s", episode_id="e", index=0, task="t", subtasks=("t",), seed=0)


class CountingChunks(BasePolicy):
    """Chunk of ``k`` actions; row j of the chunk queried at call c is (c, j)."""

    def __init__(self, k=4):
        self.k, self.calls = k, 0

    def reset(self, episode, action_spec):
        super().reset(episode, action_spec)
        self.calls = 0

    def act(self, obs):
        c = self.calls
        self.calls += 1
        return np.array([[c, j] for j in range(self.k)], dtype=float)


def _obs(subtask=0):
    return Observation(images={}, proprio=np.zeros(1), instruction="x", subtask_index=subtask)


def test_open_loop_truncates_to_chunk_size_then_replan_steps():
    p = OpenLoopChunks(CountingChunks(10), chunk_size=8, replan_steps=5)
    p.reset(EP, SPEC)
    np.testing.assert_array_equal(p.act(_obs())[:, 1], [0, 1, 2, 3, 4])
    assert OpenLoopChunks(CountingChunks(3), replan_steps=5).act(_obs()).shape == (3, 2)
    assert "OpenLoopChunks" in p.config()


def test_action_queue_pops_one_per_call_and_replans():
    inner = CountingChunks(4)
    p = ActionQueue(inner, replan_steps=3)
    p.reset(EP, SPEC)
    got = [tuple(p.act(_obs())) for _ in range(7)]
    assert got == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0)]
    assert tuple(p.act(_obs(subtask=1))) == (3, 0)  # a new subtask drops the queue
    p.reset(EP, SPEC)
    assert tuple(p.act(_obs(subtask=1))) == (0, 0)


def test_temporal_ensemble_weights_older_predictions_more():
    class Const(BasePolicy):
        """Every chunk predicts the value of its query index for all its steps."""

        def __init__(self):
            self.c = 0

        def act(self, obs):
            self.c += 1
            return np.full((3, 2), float(self.c - 1))

    decay = 0.5
    p = TemporalEnsemble(Const(), decay=decay)
    p.reset(EP, SPEC)
    outs = [p.act(_obs())[0] for _ in range(4)]
    w = np.exp(-decay * np.arange(3))
    assert outs[0] == 0.0
    assert outs[1] == pytest.approx((w[0] * 0 + w[1] * 1) / w[:2].sum())
    assert outs[3] == pytest.approx((w @ [1, 2, 3]) / w.sum())  # chunk 0 no longer covers step 3
    assert p.act(_obs()).shape == (2,)


def test_wrap_chunking_options():
    inner = CountingChunks()
    assert wrap_chunking(inner) is inner
    assert isinstance(wrap_chunking(inner, execution="queue", replan_steps=2), ActionQueue)
    assert isinstance(wrap_chunking(inner, execution="ensemble"), TemporalEnsemble)
    with pytest.raises(VlaBenchError, match="unknown chunk execution"):
        wrap_chunking(inner, execution="sometimes")
    with pytest.raises(VlaBenchError, match="positive integer"):
        wrap_chunking(inner, replan_steps=0)
    with pytest.raises(VlaBenchError, match="leave replan_steps unset"):
        wrap_chunking(inner, execution="ensemble", replan_steps=3)


@pytest.mark.parametrize("execution, replan", [("open_loop", 2), ("queue", 3), ("ensemble", None)])
def test_wrapped_expert_still_solves_the_toy_chain(execution, replan):
    expert = wrap_chunking(ToyExpert(chunk=4), execution=execution, replan_steps=replan)
    assert expert.privileged is True and expert.cameras == ()
    suite = ToySuite(num_episodes=2)
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    job = Job(suite="toy", suite_options={}, policy="x", policy_options={}, reset_policy_each_subtask=True)
    for spec in suite.episodes("main"):
        r = run_episode(env, expert, spec, job)
        assert r.error is None and r.success


def test_observation_history_pads_with_oldest_and_stacks():
    h = ObservationHistory(3)
    with pytest.raises(VlaBenchError, match="empty"):
        h.observations()
    for i in range(2):
        h.push(Observation(images={"cam": np.full((2, 2, 3), i, np.uint8)}, proprio=np.array([i, i]),
                           instruction="x"))
    assert h.images("cam")[:, 0, 0, 0].tolist() == [0, 0, 1]
    for i in range(2, 5):
        h.push(Observation(images={"cam": np.full((2, 2, 3), i, np.uint8)}, proprio=np.array([i, i]),
                           instruction="x"))
    assert h.proprio()[:, 0].tolist() == [2, 3, 4] and len(h) == 3
    with pytest.raises(VlaBenchError, match="camera 'wrist' missing"):
        h.images("wrist")
