"""CALVIN episodes do not depend on what ran before in the process (project issue #11).

Every reset rebuilds the PyBullet world (``fresh_physics=True``), so an episode run after other episodes in
the same env gives the same result and bit-identical robot_obs/scene_obs trajectory as in a fresh env, and
the official reference of spec §7.4 (a fresh upstream process) still holds after other episodes.
"""
import hashlib
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")
os.environ.setdefault("VLA_BENCH_ASSETS", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "assets"))

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.calvin.sim import CalvinSim  # noqa: E402
from vla_bench.types import VlaBenchError  # noqa: E402

from test_calvin_env import ACTIONS, REF_SHA  # noqa: E402  (spec §7.4: fresh-process reset + 40 actions)

pytestmark = pytest.mark.calvin

STATE_ONLY = EnvConfig(cameras=(), privileged=True)


@pytest.fixture(scope="module")
def suite():
    return make_suite("calvin")


@pytest.fixture(scope="module")
def episodes(suite):
    return suite.episodes("ABC_D")[:3]


def rollout(env, spec):
    """calvin-expert on one sequence (the runner's loop, one action at a time): result and state trajectory."""
    policy = make_policy("calvin-expert")
    obs = env.reset(spec)
    policy.reset(spec, env.action_spec)
    rows = [np.concatenate([obs.state["robot_obs"], obs.state["scene_obs"]])]
    while True:
        res = env.step(env.action_spec.validate(policy.act(obs))[0])
        obs = res.obs
        rows.append(np.concatenate([obs.state["robot_obs"], obs.state["scene_obs"]]))
        if res.done:
            break
        if res.subtask_changed:
            policy.reset(spec, env.action_spec)  # CALVIN resets the policy at every subtask
    subtasks = [(s.name, s.success, s.steps) for s in env.summary()["subtasks"]]
    return (res.success, res.subtasks_completed, len(rows) - 1, subtasks), np.stack(rows)


@pytest.fixture(scope="module")
def fresh(suite, episodes):
    """Each sequence alone in a new env (a new PyBullet client)."""
    out = {}
    for spec in episodes:
        env = suite.make_env(STATE_ONLY)
        try:
            out[spec.episode_id] = rollout(env, spec)
        finally:
            env.close()
    return out


def test_episodes_after_other_episodes_equal_fresh_env(suite, episodes, fresh):
    env = suite.make_env(STATE_ONLY)
    try:
        for spec in [*episodes[::-1], episodes[0], episodes[0]]:  # reversed, then one repeated back to back
            result, traj = rollout(env, spec)
            ref_result, ref_traj = fresh[spec.episode_id]
            assert result == ref_result, spec.episode_id
            assert traj.shape == ref_traj.shape and np.array_equal(traj, ref_traj), spec.episode_id
    finally:
        env.close()
    assert sum(r[1] for r, _ in fresh.values()) > 0, "the expert should touch the scene (contacts carry state)"


def test_carry_over_is_visible_without_fresh_physics(suite, episodes, fresh):
    """The check above can see the old behaviour: a reused world changes the next sequence's trajectory."""
    env = suite.make_env(STATE_ONLY)
    env.sim.fresh_physics = False
    try:
        rollout(env, episodes[0])
        _, traj = rollout(env, episodes[1])
    finally:
        env.close()
    ref = fresh[episodes[1].episode_id][1]
    assert traj.shape != ref.shape or not np.array_equal(traj, ref)


def test_official_fresh_process_reference_after_other_episodes(suite, episodes):
    env = suite.make_env(STATE_ONLY)
    try:
        rollout(env, episodes[1])
        sim = env.sim
        for _ in range(3):  # leave a closed gripper behind: upstream keeps that command over its resets
            sim.step(np.array([0, 0, 0, 0, 0, 0, -1.0]), render=False)
        spec = episodes[0]
        o = sim.reset(spec.init_state["robot_obs"], spec.init_state["scene_obs"])
        rows = [np.concatenate([o["robot_obs"], o["scene_obs"]])]
        for a in ACTIONS:
            o = sim.step(np.array(a, dtype=float), render=False)
            rows.append(np.concatenate([o["robot_obs"], o["scene_obs"]]))
        assert rows[0][14] == 1.0  # the stored gripper action is the construction value, not the last episode's
        assert hashlib.sha256(np.stack(rows).astype("<f8").tobytes()).hexdigest() == REF_SHA
        assert sim.robot == 0 and sim.table == 5 and sim.plane == 6  # uids as in a fresh world
    finally:
        env.close()


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
def test_images_after_a_rebuild_equal_a_fresh_sim(episodes, renderer):
    act = np.array([0.5, 0, -0.5, 0, 0, 0.3, -1.0])
    spec = episodes[1]

    def frames(sim):
        out = [sim.reset(spec.init_state["robot_obs"], spec.init_state["scene_obs"])["rgb_obs"]]
        out.append({k: sim.render(k[4:])[0] for k in out[0]})  # the same state again: must not change
        out += [sim.step(act)["rgb_obs"] for _ in range(3)]
        return out

    try:
        a = CalvinSim("D", cameras=("static", "gripper"), renderer=renderer)
    except VlaBenchError as exc:  # no libEGL here
        pytest.skip(str(exc))
    b = CalvinSim("D", cameras=("static", "gripper"), renderer=renderer)
    try:
        b.reset(episodes[0].init_state["robot_obs"], episodes[0].init_state["scene_obs"])
        for _ in range(5):
            b.step(-act, render=False)
        fa, fb = frames(a), frames(b)
        assert all(np.array_equal(fa[0][k], fa[1][k]) for k in fa[0]), "first frame of a client is not steady"
        for x, y in zip(fa, fb):
            assert x.keys() == y.keys() == {"rgb_static", "rgb_gripper"}
            assert all(np.array_equal(x[k], y[k]) for k in x)
    finally:
        a.close()
        b.close()
