"""The CALVIN scripted expert on real PyBullet rollouts: every subtask family from an official initial
condition (chains cut to the first one or two subtasks), scenes A-C, and the privileged-channel guard."""
import dataclasses
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")
os.environ.setdefault("VLA_BENCH_ASSETS", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "assets"))

from vla_bench.suites.calvin.expert import CalvinExpertPolicy  # noqa: E402
from vla_bench.registry import make_policy  # noqa: E402
from vla_bench.episode import Job, run_episode  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.calvin import CalvinSuite  # noqa: E402
from vla_bench.types import VlaBenchError  # noqa: E402

pytestmark = pytest.mark.calvin

JOB = Job("calvin", {}, "calvin-expert", {}, reset_policy_each_subtask=True)


@pytest.fixture(scope="module")
def episodes():
    return CalvinSuite(num_sequences=200).episodes()


@pytest.fixture(scope="module")
def env():
    e = CalvinSuite().make_env(EnvConfig(cameras=(), privileged=True))
    yield e
    e.close()


def first_chain(episodes, *prefix):
    """The first official episode whose chain starts with subtasks matching ``prefix`` (substrings),
    cut to len(prefix) subtasks."""
    for ep in episodes:
        if all(p in t for p, t in zip(prefix, ep.subtasks)):
            n = len(prefix)
            return dataclasses.replace(ep, subtasks=ep.subtasks[:n], instructions=ep.instructions[:n])
    raise AssertionError(f"no official sequence starts with {prefix}")


def rollout(env, ep):
    res = run_episode(env, CalvinExpertPolicy(), ep, JOB)
    assert res.error is None, res.error
    return res


FAMILIES = [
    ("open_drawer",), ("close_drawer",), ("move_slider_left",), ("move_slider_right",),
    ("turn_on_led",), ("turn_off_led",), ("turn_on_lightbulb",), ("turn_off_lightbulb",),
    ("lift_", "place_in_slider"), ("block_slider", "place_in_drawer"), ("block_table", "stack_block", "unstack"),
    ("rotate_", ), ("rotate_", "push_"), ("push_into_drawer",),
]


@pytest.mark.parametrize("prefix", FAMILIES, ids=["+".join(p) for p in FAMILIES])
def test_expert_solves_each_family(env, episodes, prefix):
    ep = first_chain(episodes, *prefix)
    res = rollout(env, ep)
    assert [s.success for s in res.subtasks] == [True] * len(ep.subtasks), res.subtasks
    assert all(s.steps < 360 for s in res.subtasks)


def test_lift_from_drawer_mid_chain(env, episodes):
    # place_in_drawer then lift_*_drawer: the second subtask starts from the scene the first one left
    for ep in episodes:
        for i in range(4):
            if ep.subtasks[i] == "place_in_drawer" and "block_drawer" in ep.subtasks[i + 1]:
                cut = dataclasses.replace(ep, subtasks=ep.subtasks[:i + 2], instructions=ep.instructions[:i + 2])
                res = rollout(env, cut)
                assert res.subtasks_completed == i + 2, res.subtasks
                return
    pytest.skip("no place_in_drawer -> lift_*_drawer pair in the first 200 sequences")


@pytest.mark.parametrize("scene", ["A", "B", "C"])
def test_expert_transfers_to_other_scenes(scene):
    suite = CalvinSuite(num_sequences=200, scene=scene)
    eps = suite.episodes()
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    try:
        for prefix in (("open_drawer",), ("turn_on_led",), ("move_slider_left",)):
            res = rollout(env, first_chain(eps, *prefix))
            assert res.subtasks[0].success, (scene, prefix, res.subtasks)
    finally:
        env.close()


def test_expert_needs_the_privileged_channel(episodes):
    env = CalvinSuite().make_env(EnvConfig(cameras=()))
    try:
        policy = make_policy("calvin-expert")
        assert policy.privileged is True and policy.cameras == ()
        ep = episodes[0]
        obs = env.reset(ep)
        policy.reset(ep, env.action_spec)
        assert obs.privileged is None
        with pytest.raises(VlaBenchError, match="privileged"):
            policy.act(obs)
    finally:
        env.close()


def test_expert_rejects_absolute_actions(episodes):
    from vla_bench.suites.calvin.protocol import ABSOLUTE_SPEC

    with pytest.raises(VlaBenchError, match="relative"):
        CalvinExpertPolicy().reset(episodes[0], ABSOLUTE_SPEC)


def test_actions_stay_in_range(env, episodes):
    ep = next(e for e in episodes if e.subtasks[0].startswith("lift_"))
    policy = CalvinExpertPolicy()
    obs = env.reset(ep)
    policy.reset(ep, env.action_spec)
    for _ in range(60):
        a = np.asarray(policy.act(obs))
        assert a.shape == (7,) and np.all(np.abs(a) <= 1.0) and a[6] in (-1.0, 1.0)
        res = env.step(a)
        assert not res.truncated
        obs = res.obs
