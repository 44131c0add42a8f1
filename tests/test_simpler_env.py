"""Real SimplerEnv (ManiSkill3 / SAPIEN on lavapipe) rollouts: overlay images, step limits, the expert."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

if importlib.util.find_spec("mani_skill") is None:  # not imported here: the suite sets MS_ASSET_DIR first
    pytest.skip("mani_skill (the simpler extra) is not installed", allow_module_level=True)

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.episode import Job, run_episode  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.types import EpisodeSpec, VlaBenchError  # noqa: E402

pytestmark = pytest.mark.simpler

CAM = "3rd_view_camera"


@pytest.fixture(scope="module")
def suite():
    return make_suite("simpler")


@pytest.fixture(scope="module")
def first_episodes(suite):
    eps = suite.episodes()
    return {t: next(e for e in eps if e.task == t and e.init_state["episode_id"] == 1) for t in suite.tasks()}


@pytest.fixture(scope="module")
def physics_env(suite):
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    yield env
    env.close()


def _overlay_photo(asset_dir, scene):
    import cv2

    name = "bridge_real_eval_1.png" if scene == "flat_table" else "bridge_sink.png"
    img = cv2.imread(str(asset_dir / "data/tasks/bridge_v2_real2sim_dataset/real_inpainting" / name))
    return cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (640, 480))


def test_rgb_smoke_rollout_every_task(suite, first_episodes):
    from vla_bench.suites.simpler.tasks import TASKS

    env = suite.make_env(EnvConfig())
    try:
        assert env.action_spec.dim == 7 and env.action_spec.gripper_index == 6
        first_frames = {}
        for task, spec in first_episodes.items():
            obs = env.reset(spec)
            img = obs.images[CAM]
            assert img.shape == (480, 640, 3) and img.dtype == np.uint8
            assert obs.instruction == spec.instructions[0] and obs.privileged is None
            assert obs.proprio.shape == (8,) and obs.proprio[-1] == pytest.approx(1.0, abs=0.05)  # gripper open
            # green screen: most pixels are the real photo, the robot and kept objects are rendered on top
            photo = _overlay_photo(env.asset_dir, TASKS[task].scene)
            same = (np.abs(img.astype(int) - photo).sum(-1) == 0).mean()
            assert 0.8 < same < 0.99, f"{task}: {same:.3f} of the pixels equal the overlay photo"
            first_frames[task] = img
            for _ in range(3):
                res = env.step(np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 1.0]))
            assert not res.done and res.obs.images[CAM].shape == (480, 640, 3)
            assert res.info["elapsed_steps"] == 3
            assert not np.array_equal(res.obs.images[CAM], img)  # the arm moved up in the image
        # the sink scene was built last: the flat-table envs must still render their own photo
        spoon = next(iter(first_episodes))
        again = env.reset(first_episodes[spoon]).images[CAM]
        assert np.array_equal(again, first_frames[spoon])
    finally:
        env.close()


def test_lazy_frames_equal_an_env_that_renders_every_step(suite, first_episodes):
    """Frames (green-screen overlay included) are rendered only when read: read at steps 0, k, 2k they equal
    those of an env whose every step renders, as ManiSkill's own step does; the physics is identical; a frame
    read after the env stepped on is an error."""
    import pickle

    from vla_bench.suites.simpler.env import SimplerEpisodeEnv
    from vla_bench.types import LazyImages

    spec = first_episodes["PutCarrotOnPlateInScene-v1"]
    lazy, eager = suite.make_env(EnvConfig()), SimplerEpisodeEnv(suite, EnvConfig(), lazy=False)
    rng = np.random.default_rng(2)
    actions = np.clip(rng.normal(0, 0.02, (10, 7)), -1, 1)
    actions[:, 6] = np.where(np.arange(10) < 5, 1.0, -1.0)
    try:
        ol, oe = lazy.reset(spec), eager.reset(spec)
        assert isinstance(ol.images, LazyImages) and isinstance(oe.images, dict)
        assert np.array_equal(ol.images[CAM], oe.images[CAM])
        for t, a in enumerate(actions, start=1):
            stale = ol
            rl, re_ = lazy.step(a), eager.step(a)
            ol, oe = rl.obs, re_.obs
            assert ol.images.rendered == ()
            assert ol.proprio.tolist() == oe.proprio.tolist() and rl.info == re_.info
            if t == 2:
                with pytest.raises(VlaBenchError, match="after the env stepped on"):
                    stale.images[CAM]
            if t % 5 == 0:
                assert np.array_equal(ol.images[CAM], oe.images[CAM]), t
        ul, ue = lazy._env.unwrapped, eager._env.unwrapped
        assert np.array_equal(ul.agent.robot.get_qpos().numpy(), ue.agent.robot.get_qpos().numpy())
        assert np.array_equal(ul.agent.robot.get_qvel().numpy(), ue.agent.robot.get_qvel().numpy())
        src = ul.source_obj_name
        assert np.array_equal(ul.objs[src].pose.raw_pose.numpy(), ue.objs[src].pose.raw_pose.numpy())
        assert isinstance(pickle.loads(pickle.dumps(ol.images)), dict)
    finally:
        lazy.close()
        eager.close()


def test_expert_succeeds_and_zero_policy_fails(suite, physics_env):
    spec = next(e for e in suite.episodes() if e.task == "PutCarrotOnPlateInScene-v1")
    job = Job(suite="simpler", suite_options={}, policy="simpler-expert", policy_options={})
    res = run_episode(physics_env, make_policy("simpler-expert"), spec, job)
    assert res.error is None, res.error
    assert res.success and res.steps == spec.max_steps  # the official protocol runs to the step limit
    assert res.metrics["grasped"] and res.metrics["src_on_target_final"]
    assert res.metrics["first_success_step"] < spec.max_steps

    zero = run_episode(physics_env, make_policy("zero"), spec, job)
    assert zero.error is None, zero.error
    assert not zero.success and zero.steps == spec.max_steps
    assert not zero.metrics["grasped"]


def test_privileged_state_and_bad_episodes(suite, physics_env):
    spec = next(e for e in suite.episodes() if e.task == "StackGreenCubeOnYellowCubeBakedTexInScene-v1")
    obs = physics_env.reset(spec)
    assert obs.images == {}
    pv = obs.privileged
    assert pv["source_name"] == "baked_green_cube_3cm" and pv["target_pose"].shape == (7,)
    assert np.linalg.norm(pv["source_pose"][:2] - pv["target_pose"][:2]) > 0.05
    with pytest.raises(VlaBenchError, match="unknown task"):
        physics_env.reset(EpisodeSpec("simpler", "widowx_bridge", "x/0", 0, "OpenDrawer-v1", ("OpenDrawer-v1",), 0,
                                      init_state={"episode_id": 0}))
    with pytest.raises(VlaBenchError, match="episode_id"):
        physics_env.reset(EpisodeSpec("simpler", "widowx_bridge", "x/99", 0, spec.task, (spec.task,), 0,
                                      init_state={"episode_id": 99}))
    with pytest.raises(VlaBenchError, match="unknown camera"):
        suite.make_env(EnvConfig(cameras=("wrist",)))
