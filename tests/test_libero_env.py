"""Real LIBERO rollouts (robosuite/MuJoCo, EGL or OSMesa on CPU): rendering, protocol limits, the expert."""
from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

# find_spec, not importorskip: importing robosuite before the suite's set-up would write /tmp/robosuite.log
if importlib.util.find_spec("robosuite") is None or importlib.util.find_spec("libero") is None:
    pytest.skip("LIBERO is not installed (pip install -e '.[libero]')", allow_module_level=True)
pytestmark = pytest.mark.libero

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.types import VlaBenchError  # noqa: E402


@pytest.fixture(scope="module")
def suite():
    return make_suite("libero")


@pytest.fixture(scope="module")
def spec(suite):
    return suite.episodes("libero_spatial")[0]


def test_smoke_rollout_renders_both_cameras(suite, spec):
    env = suite.make_env(EnvConfig())  # official: both cameras, 256 px
    try:
        obs = env.reset(spec)
        assert set(obs.images) == {"agentview", "wrist"}
        assert obs.instruction == spec.instructions[0] and obs.step == 0
        assert obs.proprio.shape == (8,) and obs.privileged is None
        assert np.allclose(obs.proprio[:3], obs.state["robot0_eef_pos"])
        assert np.allclose(obs.proprio[6:], obs.state["robot0_gripper_qpos"])
        first = {k: v.copy() for k, v in obs.images.items()}
        for cam, img in obs.images.items():
            assert img.shape == (256, 256, 3) and img.dtype == np.uint8
            assert img.std() > 10, f"{cam} looks blank"
        assert not np.array_equal(obs.images["agentview"], obs.images["wrist"])
        action = np.array([0.6, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0])
        for i in range(20):
            res = env.step(action)
            assert not res.done and not res.success and res.obs.step == i + 1
        moved = res.obs.state["robot0_eef_pos"] - obs.state["robot0_eef_pos"]
        assert moved[0] > 0.05 and moved[2] < -0.03, moved
        assert res.obs.state["robot0_gripper_qpos"][0] < 0.01  # closed by the +1 command
        assert np.abs(res.obs.images["wrist"].astype(int) - first["wrist"]).mean() > 3
        summary = env.summary()
        assert summary["subtasks"][0].success is False and summary["subtasks"][0].steps == 20
    finally:
        env.close()


def test_frames_match_the_bare_libero_loop_flipped(suite, spec):
    """Same pixels and state as upstream's own loop (seed, reset, set_init_state, 10 no-ops), flipped 180."""
    from vla_bench.suites.libero import tasks as T
    from vla_bench.suites.libero.runtime import import_libero_envs

    OffScreenRenderEnv = import_libero_envs()[0].OffScreenRenderEnv  # after prepare(): no /tmp/robosuite.log

    small = make_suite("libero", image_size=96)
    env = small.make_env(EnvConfig(cameras=("agentview",)))
    bare = OffScreenRenderEnv(bddl_file_name=str(T.task("libero_spatial", 0).bddl_file),
                              camera_heights=96, camera_widths=96, camera_names=["agentview"])
    try:
        obs = env.reset(spec)
        bare.seed(0)  # the default protocol (openvla): episode 0 = trial 0 after env.seed(0)
        bare.reset()
        raw = bare.set_init_state(T.init_states("libero_spatial", 0)[0])
        for _ in range(10):
            raw, _, _, _ = bare.step([0, 0, 0, 0, 0, 0, -1])
        assert np.array_equal(obs.images["agentview"], raw["agentview_image"][::-1, ::-1])
        assert np.allclose(obs.state["robot0_joint_pos"], raw["robot0_joint_pos"])
        a = [0.3, -0.2, 0.1, 0.0, 0.1, 0.0, 1.0]
        for _ in range(3):
            obs = env.step(np.array(a)).obs
            raw, _, _, _ = bare.step(a)
        assert np.array_equal(obs.images["agentview"], raw["agentview_image"][::-1, ::-1])
        assert np.allclose(obs.state["robot0_eef_pos"], raw["robot0_eef_pos"])
    finally:
        env.close()
        bare.close()


def test_lazy_frames_equal_the_bare_loop_that_renders_every_step(suite, spec):
    """Frames are rendered only when read (a chunk of k reads one in k): the frames read at steps 0, k, 2k equal
    upstream's own loop, which renders both cameras at every step; the physics is identical; a frame read after
    the env stepped on is an error; pickling (to a policy service) renders it into a plain dict."""
    import pickle

    from vla_bench.suites.libero import tasks as T
    from vla_bench.suites.libero.runtime import import_libero_envs
    from vla_bench.types import LazyImages

    OffScreenRenderEnv = import_libero_envs()[0].OffScreenRenderEnv
    small = make_suite("libero", image_size=96)
    env = small.make_env(EnvConfig())
    bare = OffScreenRenderEnv(bddl_file_name=str(T.task("libero_spatial", 0).bddl_file), camera_heights=96,
                              camera_widths=96, camera_names=["agentview", "robot0_eye_in_hand"])
    rng = np.random.default_rng(5)
    actions = np.clip(rng.normal(0, 0.5, (21, 7)), -1, 1)
    k = 10

    def same(obs, raw, t):
        for cam, name in (("agentview", "agentview_image"), ("wrist", "robot0_eye_in_hand_image")):
            assert np.array_equal(obs.images[cam], raw[name][::-1, ::-1]), (t, cam)

    try:
        obs = env.reset(spec)
        assert isinstance(obs.images, LazyImages) and obs.images.rendered == ()
        bare.seed(0)
        bare.reset()
        raw = bare.set_init_state(T.init_states("libero_spatial", 0)[0])
        for _ in range(10):
            raw, _, _, _ = bare.step([0, 0, 0, 0, 0, 0, -1])
        same(obs, raw, 0)
        for t, a in enumerate(actions, start=1):
            stale = obs
            obs = env.step(a).obs
            raw, _, _, _ = bare.step(a)
            assert obs.images.rendered == ()  # nothing drawn until read
            if t == 2:  # the frame of step 1, never read, after step 2
                with pytest.raises(VlaBenchError, match="after the env stepped on"):
                    stale.images["wrist"]
            if t % k == 0:
                same(obs, raw, t)
        mine, theirs = env._env.env.sim.data, bare.env.sim.data
        for field in ("qpos", "qvel", "qacc_warmstart", "act"):
            assert np.array_equal(getattr(mine, field), getattr(theirs, field)), field
        ship = pickle.loads(pickle.dumps(obs.images))
        assert isinstance(ship, dict) and np.array_equal(ship["wrist"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
    finally:
        env.close()
        bare.close()


def test_expert_solves_a_pick_and_place_task_and_limits_hold(suite, spec):
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    policy = make_policy("libero-expert")
    assert policy.privileged and policy.cameras == ()
    try:
        obs = env.reset(spec)
        assert obs.images == {} and obs.privileged["goal"] == [["on", "akita_black_bowl_1", "plate_1"]]
        policy.reset(spec, env.action_spec)
        for _ in range(spec.max_steps):
            res = env.step(env.action_spec.validate(policy.act(obs))[0])
            obs = res.obs
            if res.done:
                break
        assert res.success and res.terminated and not res.truncated
        assert obs.privileged["success"]
        assert env.summary()["metrics"]["steps_to_success"] == obs.step <= spec.max_steps
        with pytest.raises(VlaBenchError, match="after the episode ended"):
            env.step(np.zeros(7))

        short = dataclasses.replace(spec, max_steps=3)  # step limit -> truncated, not success
        env.reset(short)
        flags = [env.step(np.array([0, 0, 0, 0, 0, 0, -1.0])) for _ in range(3)]
        assert [r.truncated for r in flags] == [False, False, True] and not any(r.success for r in flags)
    finally:
        env.close()


def test_expert_refuses_goals_it_cannot_do(suite):
    episode = suite.episodes("libero_10")[9 * 50]  # the mug in the microwave and close it: planned (side entry)
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    try:
        obs = env.reset(episode)
        policy = make_policy("libero-expert")
        policy.reset(episode, env.action_spec)
        assert np.asarray(policy.act(obs)).reshape(-1, 7).shape[1] == 7
        # the same real scene with a goal no skill does: turning on a bowl (not a knob)
        bowl = next(o for o in obs.privileged["objects"] if "mug" not in o)
        odd = dataclasses.replace(obs, privileged={**obs.privileged, "goal": [["Turnon", bowl]]})
        policy.reset(episode, env.action_spec)
        with pytest.raises(VlaBenchError, match="cannot do the goal"):
            policy.act(odd)
        with pytest.raises(VlaBenchError, match="privileged"):
            policy.act(dataclasses.replace(obs, privileged=None))
    finally:
        env.close()
