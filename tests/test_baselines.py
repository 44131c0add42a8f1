"""random / zero / replay baselines and the registry's plug-in paths, on the toy suite."""
import numpy as np
import pytest

from vla_bench import registry
from vla_bench.episode import Job, run_episode
from vla_bench.policy import Session
from vla_bench.suite import EnvConfig
from vla_bench.testing import ToyEnv, ToySuite
from vla_bench.types import ActionSpec, VlaBenchError

JOB = Job(suite="toy", suite_options={}, policy="x", policy_options={}, reset_policy_each_subtask=True)


def rollout(policy, index=0):
    suite = ToySuite()
    env = suite.make_env(EnvConfig(cameras=()))
    return run_episode(env, policy, suite.episodes("main")[index], JOB)


def test_random_is_seeded_per_episode():
    spec = ToySuite().episodes("main")[3]
    acts = []
    for seed in (0, 0, 1):
        p = registry.make_policy("random", seed=seed, chunk=4)
        session = Session.start(spec, ToyEnv.action_spec)
        p.reset(session)
        acts.append(p.act(session, None))
    assert acts[0].shape == (4, 3) and np.array_equal(acts[0], acts[1]) and not np.array_equal(acts[0], acts[2])
    assert set(np.unique(acts[0][:, 2])) <= {-1.0, 1.0} and np.abs(acts[0]).max() <= 1.0


def test_zero_holds_the_gripper_open_in_the_suites_convention():
    p = registry.make_policy("zero")
    libero_like = ActionSpec(dim=7, low=(-1,) * 7, high=(1,) * 7, gripper_index=6, gripper_open=-1.0)
    session = Session.start(ToySuite().episodes("main")[0], libero_like)
    p.reset(session)
    assert p.act(session, None).tolist() == [0, 0, 0, 0, 0, 0, -1.0]
    result = rollout(registry.make_policy("zero"))
    assert result.error is None and not result.success and result.metrics["final_xy"] == [0.0, 0.0]


def test_replay_reproduces_a_recorded_expert(tmp_path):
    expert = registry.make_policy("vla_bench.testing:ToyExpert")
    suite = ToySuite()
    spec = suite.episodes("main")[0]
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    obs, actions = env.reset(spec), []
    expert.reset(spec, env.action_spec)
    while True:
        a = expert.act(obs)[0]
        actions.append(a)
        res = env.step(a)
        obs = res.obs
        if res.done:
            break
    np.savez(tmp_path / "rec.npz", **{spec.episode_id: np.array(actions)})
    replayed = rollout(registry.make_policy("replay", path=str(tmp_path / "rec.npz"), chunk=3))
    assert replayed.success and replayed.steps == len(actions)
    other = rollout(registry.make_policy("replay", path=str(tmp_path / "rec.npz")), index=1)
    assert other.error and "no actions for episode 'ep001'" in other.error


@pytest.mark.parametrize("path, words", [("missing.npy", "no such file"), ("x.txt", "must be .npy or .npz")])
def test_replay_bad_input(tmp_path, path, words):
    if path.endswith(".txt"):
        (tmp_path / path).write_text("1 2 3")
    with pytest.raises(VlaBenchError, match=words):
        registry.make_policy("replay", path=str(tmp_path / path))


def test_registered_and_module_path_policies():
    registry.register_policy("my-zero", "vla_bench.adapters.baselines:ZeroPolicy")
    assert "my-zero" in registry.policy_names()
    assert type(registry.make_policy("my-zero")).__name__ == "ZeroPolicy"
    assert type(registry.make_policy("vla_bench.adapters.baselines:ZeroPolicy")).__name__ == "ZeroPolicy"
    with pytest.raises(VlaBenchError, match="has no attribute 'Nope'"):
        registry.make_policy("vla_bench.adapters.baselines:Nope")
    with pytest.raises(VlaBenchError, match="no module named 'no_such_pkg'"):
        registry.make_policy("no_such_pkg.mod:Policy")
