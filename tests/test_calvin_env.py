"""CALVIN env on real PyBullet: spec §7.4 bit-compatibility, cameras, chain logic, bad input."""
import hashlib
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")
os.environ.setdefault("VLA_BENCH_ASSETS", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "assets"))

from vla_bench.registry import make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.calvin import sequences  # noqa: E402
from vla_bench.suites.calvin.sim import CalvinSim  # noqa: E402
from vla_bench.types import ActionError, EpisodeSpec, VlaBenchError  # noqa: E402

pytestmark = pytest.mark.calvin

REF_ROBOT_OBS = [0.025868424822843045, -0.2313131826364944, 0.5712804965677825, 3.090455184366489,
                 -0.02908339967118504, 1.5001358568296401, 0.079999265105995, -1.217790424680681,
                 1.0398761151208846, 2.1197824715503697, -2.34205014, -0.8701585120731463, 1.6411883363363506,
                 0.5534499103241034, 1.0]
REF_SCENE_OBS = [0.28, 0.22, 0.0, 0.088, 1.0, 1.0, -0.24085633205640333, 0.09238823169906385, 0.4608681417204517,
                 -0.0027288998438842684, -0.0025934169218012333, 1.8859447466013783, 0.23002537860742317,
                 -0.12003233429931191, 0.4599563400942585, 0.0018869514085834108, -0.001971391553283066,
                 1.4881414775069177, 0.07034599933100182, 0.09238707166382512, 0.46087111696268174,
                 0.0018231829415301891, -0.0024921344394519427, 1.4683770643731602]
REF_STEPS = {
    1: [0.03562338240660852, -0.23180778235857952, 0.5712282689159984, 3.0905019870182366, -0.029419181519169058,
        1.5002196888804826, 0.08000000495703151],
    10: [0.19954410512431384, -0.2339007110323137, 0.5677943488271805, 3.091466028346882, -0.028380122690451138,
         1.5057044179485954, 0.08000008056848734],
    20: [0.22521197060753154, -0.23213349375515935, 0.38911910338273736, 3.089848435166694, -0.029027714650179847,
         1.7282186124742098, 0.0799991198622085],
    40: [0.2246482384699981, -0.23180941426424057, 0.37203563827971864, 3.0903717073428707, -0.029114775663166274,
         1.7499823682783684, 7.35165530367418e-08],
}
REF_SHA = "5d531e2580a37af47a13bc8ce8967452929412fc5bf69091df42484e10103f90"
ACTIONS = [(1, 0, 0, 0, 0, 0, 1)] * 10 + [(0, 0, -1, 0, 0, 0.5, 1)] * 10 + [(0, 0, 0, 0, 0, 0, -1)] * 20


@pytest.fixture(scope="module")
def suite():
    return make_suite("calvin")


@pytest.fixture(scope="module")
def episodes(suite):
    return suite.episodes("ABC_D")


@pytest.fixture(scope="module")
def state_env(suite):
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    yield env
    env.close()


def test_reference_reset_and_40_steps_are_bit_identical(episodes):
    sim = CalvinSim("D", cameras=())  # a fresh physics client, as a fresh process upstream
    try:
        ep = episodes[0]
        obs = sim.reset(ep.init_state["robot_obs"], ep.init_state["scene_obs"])
        assert obs["robot_obs"].tolist() == REF_ROBOT_OBS
        assert obs["scene_obs"].tolist() == REF_SCENE_OBS
        assert sim.target_pos.tolist() == REF_ROBOT_OBS[:3]
        info = sim.get_info()["scene_info"]
        assert info["buttons"]["base__button"]["logical_state"] == 1 and info["lights"]["led"]["logical_state"] == 1
        assert info["switches"]["base__switch"]["logical_state"] == 0
        rows = [np.concatenate([obs["robot_obs"], obs["scene_obs"]])]
        for k, a in enumerate(ACTIONS, 1):
            o = sim.step(np.array(a, dtype=float), render=False)
            rows.append(np.concatenate([o["robot_obs"], o["scene_obs"]]))
            if k in REF_STEPS:
                assert o["robot_obs"][:7].tolist() == REF_STEPS[k], f"step {k}"
            if k == 1:
                assert sim.switch_state == 1
                assert sim.target_pos.tolist() == [0.04586842482284305, -0.2313131826364944, 0.5712804965677825]
        assert rows[-1][14] == -1
        assert hashlib.sha256(np.stack(rows).astype("<f8").tobytes()).hexdigest() == REF_SHA
    finally:
        sim.close()


def test_camera_matrices_and_gripper_link(episodes):
    sim = CalvinSim("D", cameras=("static", "gripper"))
    try:
        view = [0.72324455, -0.03026059, 0.68992877, 0, 0.51412338, 0.69061059, -0.50865924, 0, -0.46107975,
                0.72259355, 0.51503795, 0, 0.21526623, -0.26317155, -4.39916897, 1]
        assert np.allclose(sim._static_view, view, atol=1e-7)
        assert np.isclose(sim._proj["static"][0], 11.43005180) and np.isclose(sim._proj["gripper"][0], 1.30322528)
        ep = episodes[0]
        sim.reset(ep.init_state["robot_obs"], ep.init_state["scene_obs"])
        pos, orn = sim.p.getLinkState(sim.robot, 14)[:2]
        assert np.allclose(pos, [0.0113859, -0.3345719, 0.7081304], atol=1e-6)
        assert np.allclose(orn, [0.0444885, 0.8034726, -0.5936761, -0.0010910], atol=1e-6)
    finally:
        sim.close()


def test_rollout_with_cameras(suite, episodes):
    env = suite.make_env(EnvConfig(depth=True))
    try:
        obs = env.reset(episodes[1])
        assert set(obs.images) == {"rgb_static", "rgb_gripper"}
        assert obs.images["rgb_static"].shape == (200, 200, 3) and obs.images["rgb_gripper"].shape == (84, 84, 3)
        assert all(im.dtype == np.uint8 and im.std() > 5 for im in obs.images.values())
        assert obs.depth["depth_static"].shape == (200, 200) and 0.01 < obs.depth["depth_static"].min() < 10
        assert obs.instruction == "press the button to turn off the led light"
        first = {k: v.copy() for k, v in obs.images.items()}
        for _ in range(6):
            res = env.step(np.array([1, 0, -1, 0, 0, 0, -1.0]))
        assert not res.done and res.obs.proprio.shape == (15,) and res.obs.state["scene_obs"].shape == (24,)
        assert np.abs(res.obs.images["rgb_gripper"].astype(int) - first["rgb_gripper"]).mean() > 1
        assert res.obs.proprio[14] == -1  # the gripper float is binarised
    finally:
        env.close()
    sim = CalvinSim("D", cameras=())  # rendering must not perturb physics (spec §7.3)
    try:
        sim.reset(episodes[1].init_state["robot_obs"], episodes[1].init_state["scene_obs"])
        for _ in range(6):
            o = sim.step(np.array([1, 0, -1, 0, 0, 0, -1.0]), render=False)
        assert o["robot_obs"].tolist() == res.obs.proprio.tolist()
        assert o["scene_obs"].tolist() == res.obs.state["scene_obs"].tolist()
    finally:
        sim.close()


def test_lazy_camera_frames_equal_eager_ones_and_expire(suite, episodes):
    """Frames are rendered only when read (a chunked policy reads one in k): the images read equal those of an
    env that renders every step, the physics is the same, and a frame read after the next step is an error."""
    import copy
    import pickle

    rng = np.random.default_rng(3)
    actions = np.clip(rng.normal(0, 0.6, (25, 7)), -1, 1)
    actions[:, 6] = np.where(np.arange(25) < 12, 1.0, -1.0)
    eager, lazy = suite.make_env(EnvConfig(depth=True)), suite.make_env(EnvConfig())
    try:
        assert eager._lazy is False and lazy._lazy is True
        oe, ol = eager.reset(episodes[2]), lazy.reset(episodes[2])
        assert isinstance(oe.images, dict) and not isinstance(ol.images, dict)
        assert sorted(ol.images) == ["rgb_gripper", "rgb_static"] and len(ol.images) == 2 and bool(ol.images)
        read = {}
        for t, a in enumerate(actions):
            stale = ol
            oe, ol = eager.step(a).obs, lazy.step(a).obs
            assert oe.proprio.tolist() == ol.proprio.tolist()
            assert oe.state["scene_obs"].tolist() == ol.state["scene_obs"].tolist()
            if t % 10 == 9:  # read one frame in ten, as a chunk of 10 does
                read[t] = {k: v.copy() for k, v in ol.images.items()}
                for k, v in oe.images.items():
                    assert np.array_equal(read[t][k], v), (t, k)
            if t == 3:
                with pytest.raises(VlaBenchError, match="after the env stepped"):
                    stale.images["rgb_static"]
        assert np.abs(read[9]["rgb_static"].astype(int) - read[19]["rgb_static"]).mean() > 0.1  # frames differ
        ship = pickle.loads(pickle.dumps(ol.images))  # to a policy service: rendered, a plain dict
        assert isinstance(ship, dict) and np.array_equal(ship["rgb_gripper"], oe.images["rgb_gripper"])
        assert np.array_equal(copy.deepcopy(ol.images)["rgb_static"], oe.images["rgb_static"])
    finally:
        eager.close()
        lazy.close()


def test_state_only_privileged_channel(state_env, episodes):
    obs = state_env.reset(episodes[0])
    assert obs.images == {} and obs.privileged is not None
    priv = obs.privileged
    assert {"info", "tcp_pos", "blocks", "table_links", "table_joints", "uids", "subtask_start_info"} <= set(priv)
    assert priv["uids"]["table"] == 5 and priv["blocks"]["block_red"]["uid"] == 2
    assert np.allclose(priv["table_links"]["button_link"]["pos"], [-0.12, -0.12, 0.46], atol=2e-3)
    assert np.allclose(priv["tcp_pos"], obs.proprio[:3])
    assert priv["table_joints"]["base__drawer"]["limits"] == pytest.approx((0.0, 0.22))


def _spec(subtasks, cond_index=0, max_steps=360):
    cond = sequences.initial_conditions()[cond_index]
    robot_obs, scene_obs = sequences.condition_to_obs(cond)
    return EpisodeSpec(suite="calvin", split="ABC_D", episode_id="t", index=0, task=subtasks[0],
                       subtasks=tuple(subtasks), seed=0, instructions=tuple(f"do {t}" for t in subtasks),
                       init_state={"robot_obs": robot_obs.tolist(), "scene_obs": scene_obs.tolist()},
                       max_steps=max_steps)


def _set_joint(env, joint, value):
    env.sim.p.resetJointState(env.sim.table, env.sim.joint_index[joint], value)


def test_chain_moves_on_without_reset_and_stops_at_first_failure(state_env):
    # condition 0: led 0, bulb 0, slider right, drawer closed
    spec = _spec(["open_drawer", "move_slider_left", "turn_on_lightbulb", "close_drawer", "move_slider_right"])
    obs = state_env.reset(spec)
    zero = np.zeros(7)
    assert obs.instruction == "do open_drawer"
    res = state_env.step(zero)
    assert not res.subtask_changed
    _set_joint(state_env, "base__slide", 0.2)  # the wrong subtask's goal: ignored (only the current one counts)
    _set_joint(state_env, "base__drawer", 0.2)
    res = state_env.step(zero)
    assert res.subtask_changed and res.subtasks_completed == 1 and not res.done
    assert res.obs.instruction == "do move_slider_left" and res.obs.subtask_index == 1
    res = state_env.step(zero)  # the slider moved before this subtask started: fresh start info, no success
    assert not res.subtask_changed and res.subtasks_completed == 1
    for _ in range(359):
        res = state_env.step(zero)
    assert res.truncated and not res.success and res.subtasks_completed == 1
    summary = state_env.summary()["subtasks"]
    assert [(s.name, s.success, s.steps) for s in summary] == [("open_drawer", True, 2), ("move_slider_left", False, 360)]
    with pytest.raises(VlaBenchError, match="reset"):
        state_env.step(zero)


def test_chain_of_five_terminates_with_success(state_env):
    spec = _spec(["open_drawer", "move_slider_left", "turn_on_lightbulb", "close_drawer", "move_slider_right"])
    state_env.reset(spec)
    goals = [("base__drawer", 0.2), ("base__slide", 0.2), ("base__switch", 0.088), ("base__drawer", 0.0),
             ("base__slide", 0.0)]
    for k, (joint, value) in enumerate(goals):
        _set_joint(state_env, joint, value)
        res = state_env.step(np.zeros(7))
        assert res.subtasks_completed == k + 1
    assert res.terminated and res.success and not res.subtask_changed
    assert [s.success for s in state_env.summary()["subtasks"]] == [True] * 5


def test_absolute_actions_reach_the_target(suite, episodes):
    env = make_suite("calvin", action_mode="absolute").make_env(EnvConfig(cameras=()))
    try:
        assert env.action_spec.mode == "absolute"
        obs = env.reset(episodes[0])
        goal = obs.proprio[:6] + np.array([0.1, 0.05, -0.05, 0, 0, 0])
        for _ in range(30):
            res = env.step(np.concatenate([goal, [1.0]]))
        assert np.allclose(res.obs.proprio[:3], goal[:3], atol=5e-3)
    finally:
        env.close()
    assert "action_mode=absolute" in make_suite("calvin", action_mode="absolute").protocol("ABC_D").deviations[0]


@pytest.mark.parametrize("scene", ["A", "B", "C"])
def test_other_scenes_build_and_reset(scene):
    sim = CalvinSim(scene, cameras=())
    try:
        obs = sim.reset()  # default reset: random non-overlapping blocks
        assert obs["scene_obs"].shape == (24,) and np.all(obs["scene_obs"][8::6] > 0.4)
        assert sim.joint_limits["base__slide"][1] == pytest.approx({"A": 0.28, "B": 0.304, "C": 0.24}[scene])
    finally:
        sim.close()


def test_bad_input(suite, state_env, episodes):
    with pytest.raises(VlaBenchError, match="unknown split"):
        suite.episodes("A_B")
    with pytest.raises(VlaBenchError, match="scene"):
        make_suite("calvin", scene="E")
    with pytest.raises(VlaBenchError, match="num_sequences"):
        make_suite("calvin", num_sequences=0)
    with pytest.raises(VlaBenchError, match="camera"):
        suite.make_env(EnvConfig(cameras=("rgb_tactile",)))
    ep = episodes[0]
    bad = EpisodeSpec(**{**ep.to_dict(), "subtasks": ep.subtasks, "instructions": ep.instructions,
                         "init_state": {"robot_obs": [0.0] * 3, "scene_obs": ep.init_state["scene_obs"]}})
    with pytest.raises(VlaBenchError, match="robot_obs"):
        state_env.reset(bad)
    with pytest.raises(VlaBenchError, match="init_state needs"):
        state_env.reset(EpisodeSpec(**{**ep.to_dict(), "subtasks": ep.subtasks, "init_state": {"foo": 1}}))
    with pytest.raises(VlaBenchError, match="unknown subtask"):
        state_env.reset(EpisodeSpec(**{**ep.to_dict(), "subtasks": ("fly",), "instructions": ()}))
    state_env.reset(ep)
    with pytest.raises(ActionError, match="7 finite"):
        state_env.step(np.zeros(6))
    with pytest.raises(ActionError, match="7 finite"):
        state_env.step(np.array([np.nan] * 7))


def test_protocol_and_episode_specs(suite, episodes):
    pr = suite.protocol("D_D")
    assert pr.constants["ep_len"] == 360
    # reset_policy_each_subtask moved from the constants onto EvalProtocol in the core refactor
    assert getattr(pr, "reset_policy_each_subtask", None) or pr.constants["reset_policy_each_subtask"]
    assert pr.asset_checksums["conf/scene/calvin_scene_D.yaml"].startswith("f4515e43")
    ep = episodes[0]
    assert ep.episode_id == "seq0000" and ep.seed == 2138410836 and ep.max_steps == 360
    assert ep.instructions[0] == "take the blue block and rotate it to the right"
    assert ep.init_state["scene_obs"][11] == 1.8859410064104645 and len(ep.init_state["robot_obs"]) == 15
    assert [e.episode_id for e in suite.episodes("ABCD_D")] == [e.episode_id for e in episodes]
    dev = make_suite("calvin", num_sequences=500).protocol("ABC_D").deviations
    assert any("num_sequences=500" in d for d in dev)


def test_chain_length_cuts_every_sequence_and_is_a_deviation(episodes, state_env):
    short = make_suite("calvin", chain_length=1)
    eps = short.episodes("ABC_D")
    assert [e.episode_id for e in eps] == [e.episode_id for e in episodes]
    assert all(e.subtasks == f.subtasks[:1] and e.instructions == f.instructions[:1] for e, f in zip(eps, episodes))
    pr = short.protocol("ABC_D")
    assert pr.constants["chain_length"] == 1 and pr.fingerprint() != make_suite("calvin").protocol("ABC_D").fingerprint()
    assert any(d.startswith("chain_length=1") for d in pr.deviations)
    assert not any("chain_length" in d for d in make_suite("calvin").protocol("ABC_D").deviations)
    # a one-subtask episode terminates with success on its first subtask
    spec = _spec(["open_drawer"])
    state_env.reset(spec)
    _set_joint(state_env, "base__drawer", 0.2)
    res = state_env.step(np.zeros(7))
    assert res.terminated and res.success and res.subtasks_completed == 1
    with pytest.raises(VlaBenchError, match="chain_length"):
        make_suite("calvin", chain_length=6)
