"""A tiny UD-VLA model driving a real CALVIN rollout through the real runner (random weights: success is
not expected; a well-formed action chunk every call is)."""
import numpy as np
import pytest

pytest.importorskip("torch")
pytestmark = [pytest.mark.udvla, pytest.mark.calvin]

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.episode import Job, run_episode  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402


class Recording:
    """Wraps the policy to check every chunk it returns."""

    def __init__(self, inner):
        self.inner, self.chunks = inner, []
        self.privileged, self.cameras, self.name = inner.privileged, inner.cameras, "udvla"

    def reset(self, episode, action_spec):
        self.inner.reset(episode, action_spec)

    def act(self, obs):
        assert obs.images["rgb_static"].shape == (200, 200, 3)
        assert obs.images["rgb_gripper"].shape == (84, 84, 3)
        chunk = self.inner.act(obs)
        self.chunks.append(np.asarray(chunk))
        return chunk


def test_tiny_udvla_drives_calvin_through_runner():
    suite = make_suite("calvin")
    spec = suite.episodes("ABC_D")[0]
    spec = type(spec)(**{**spec.__dict__, "max_steps": 12})  # a short subtask keeps the test quick
    policy = Recording(make_policy("udvla", seed=0))
    env = suite.make_env(EnvConfig(cameras=None))
    try:
        job = Job(suite="calvin", suite_options={}, policy="udvla", policy_options={},
                  reset_policy_each_subtask=True)
        result = run_episode(env, policy, spec, job)
    finally:
        env.close()
    assert result.error is None, result.error
    assert result.steps == 12 and result.subtasks_completed == 0
    assert len(policy.chunks) >= 2
    for c in policy.chunks:
        assert c.ndim == 2 and c.shape[1] == 7 and np.isfinite(c).all()
        assert set(np.unique(c[:, 6])) <= {-1.0, 1.0}
        assert np.abs(c[:, :6]).max() <= 1.0
