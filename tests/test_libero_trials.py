"""Episode k = trial k of LIBERO's published loop, fixture layout included, in any order, worker or policy.

The reference is LIBERO's own env run live here as the published loops run it: one env per task,
``env.seed(s)`` once, then per trial ``reset()``, ``set_init_state(init_states[k])`` and 10 no-op steps.
Renders are 64 px on both sides, and poses come from physics-only envs, to stay fast on a CPU.
"""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

if importlib.util.find_spec("robosuite") is None or importlib.util.find_spec("libero") is None:
    pytest.skip("LIBERO is not installed (pip install -e '.[libero]')", allow_module_level=True)
pytestmark = pytest.mark.libero

from vla_bench.registry import make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.libero import protocol as P  # noqa: E402
from vla_bench.suites.libero import replay as R  # noqa: E402
from vla_bench.suites.libero import tasks as T  # noqa: E402
from vla_bench.types import VlaBenchError  # noqa: E402

SIZE = 64
TRIALS = tuple(range(8))
TASKS = (("libero_spatial", 0), ("libero_goal", 0))
FRAME_TRIALS = (0, 1)
SNAP = ("body_pos", "body_quat", "xpos", "xquat", "qpos")


@pytest.fixture(scope="module", autouse=True)
def fresh_rng_cache(tmp_path_factory):
    """An empty plan cache: this module runs the first-time path, then reads what it wrote."""
    mp = pytest.MonkeyPatch()
    mp.setenv("VLA_BENCH_LIBERO_RNG_CACHE", str(tmp_path_factory.mktemp("libero-rng")))
    R._MEMO.clear()
    yield
    R._MEMO.clear()
    mp.undo()


def snapshot(inner) -> dict[str, np.ndarray]:
    m, d = inner.sim.model, inner.sim.data
    return {"body_pos": m.body_pos.copy(), "body_quat": m.body_quat.copy(), "xpos": d.xpos.copy(),
            "xquat": d.xquat.copy(), "qpos": d.qpos.copy()}


def fixture_rows(inner) -> list[int]:
    return [inner.sim.model.body_name2id(f.root_body) for f in inner.fixtures_dict.values()]


def published_loop(split, task_id, seed, trials, cameras=True):
    """LIBERO's own env, driven as UD-VLA / OpenVLA / openpi drive it."""
    from vla_bench.suites.libero.runtime import import_libero_envs

    envs = import_libero_envs()[0]  # after prepare(): GL backend, no /tmp/robosuite.log
    bddl = str(T.task(split, task_id).bddl_file)
    if cameras:
        env = envs.OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=SIZE, camera_widths=SIZE,
                                      camera_names=["agentview"])
    else:
        from libero.libero.envs.env_wrapper import ControlEnv

        env = ControlEnv(bddl_file_name=bddl, camera_names=["agentview"], use_camera_obs=False,
                         has_offscreen_renderer=False)
    rows = []
    try:
        env.seed(seed)
        for k in trials:
            rng = np.random.get_state()
            env.reset()
            raw = env.set_init_state(T.init_states(split, task_id)[k])
            for _ in range(P.NUM_WAIT_STEPS):
                raw, _, _, _ = env.step(list(P.DUMMY_ACTION))
            rows.append({"rng": rng, "snap": snapshot(env.env), "object_state": raw["object-state"].copy(),
                         "frame": raw["agentview_image"][::-1, ::-1].copy() if cameras else None})
        rows.append({"rng": np.random.get_state()})  # after the last reset
        fixtures = fixture_rows(env.env)
    finally:
        env.close()
    return rows, fixtures


@pytest.fixture(scope="module")
def official():
    """Poses of trials 0..7 (physics-only env: cameras draw nothing and move nothing) and, from a camera env
    run the same way, the agentview frames of trials 0 and 1."""
    out = {}
    for key in TASKS:
        rows, fixtures = published_loop(*key, 0, TRIALS, cameras=False)
        framed, _ = published_loop(*key, 0, FRAME_TRIALS, cameras=True)
        for k in FRAME_TRIALS:
            assert_same_layout(framed[k]["snap"], rows[k]["snap"], f"camera vs physics-only upstream env, trial {k}")
            rows[k]["frame"] = framed[k]["frame"]
        out[key] = (rows, fixtures)
    return out


@pytest.fixture(scope="module")
def suite64():
    return make_suite("libero", image_size=SIZE)


def spec_of(suite, split, task_id, k):
    spec = suite.episodes(split)[task_id * P.NUM_INIT_STATES + k]
    assert spec.init_state == {"task_id": task_id, "init_state_index": k}
    return spec


def assert_same_layout(ours: dict, theirs: dict, what: str) -> None:
    for key in SNAP:
        err = float(np.max(np.abs(ours[key] - theirs[key])))
        assert err <= 1e-9, f"{what}: {key} differs by {err:.3g}"


def run(env, suite, split, task_id, trials, official_rows, frames=False):
    for k in trials:
        obs = env.reset(spec_of(suite, split, task_id, k))
        assert_same_layout(snapshot(env._env.env), official_rows[k]["snap"], f"{split} task {task_id} trial {k}")
        assert np.allclose(obs.state["object_state"], official_rows[k]["object_state"], rtol=0, atol=1e-9)
        if frames:
            assert np.array_equal(obs.images["agentview"], official_rows[k]["frame"]), f"trial {k} frame"


@pytest.mark.parametrize("split,task_id", TASKS)
def test_the_reference_has_a_layout_per_trial(official, split, task_id):
    """Guard on the test's power: the published loop moves the fixtures from trial to trial."""
    rows, fixtures = official[(split, task_id)]
    first = rows[0]["snap"]["body_pos"][fixtures]
    for k in TRIALS[1:]:
        assert np.max(np.abs(rows[k]["snap"]["body_pos"][fixtures] - first)) > 1e-3, k
    assert not np.array_equal(rows[0]["frame"], rows[1]["frame"])


@pytest.mark.parametrize("split,task_id", TASKS)
def test_one_env_in_order_then_in_reverse_matches_the_published_loop(official, suite64, split, task_id):
    rows, _ = official[(split, task_id)]
    plan = R.plan_for(split, task_id, 0)
    for k in TRIALS:  # the replayed RNG states are the published loop's, bit for bit
        assert plan.matches(k, rows[k]["rng"]), k
    env = suite64.make_env(EnvConfig(cameras=()))
    try:
        run(env, suite64, split, task_id, TRIALS, rows)
        run(env, suite64, split, task_id, TRIALS[::-1], rows)
    finally:
        env.close()


@pytest.mark.parametrize("split,task_id", TASKS)
def test_two_workers_match_the_published_loop_frames_included(official, suite64, split, task_id):
    rows, _ = official[(split, task_id)]
    a = suite64.make_env(EnvConfig(cameras=("agentview",)))
    b = suite64.make_env(EnvConfig(cameras=()))
    try:
        run(b, suite64, split, task_id, (7,), rows)  # a worker that starts late in the task
        R._MEMO.clear()  # the other worker is another process: it reads the disk cache
        run(a, suite64, split, task_id, FRAME_TRIALS[::-1], rows, frames=True)
        run(b, suite64, split, task_id, (3,), rows)
    finally:
        a.close()
        b.close()


def test_policy_draws_from_numpy_random_do_not_move_the_layout(official):
    """Physics-only env (no cameras): same layout, object state in obs.state; the RNG is left as upstream's."""
    split, task_id = TASKS[0]
    rows, _ = official[(split, task_id)]
    suite = make_suite("libero")
    env = suite.make_env(EnvConfig(cameras=()))
    try:
        for k, junk in ((6, 5), (2, 1000), (3, 0)):
            np.random.seed(12345 + k)  # what a policy (or anything else in the process) might do
            np.random.random(junk)
            obs = env.reset(spec_of(suite, split, task_id, k))
            assert obs.images == {}
            assert_same_layout(snapshot(env._env.env), rows[k]["snap"], f"trial {k} after numpy draws")
            assert np.allclose(obs.state["object_state"], rows[k]["object_state"], rtol=0, atol=1e-9)
            # After reset k the RNG is where the published loop has it before reset k + 1.
            assert R.ResetPlan.from_states([rows[k + 1]["rng"]], [0], "x").matches(0, np.random.get_state())
            for _ in range(3):  # a policy drawing actions from numpy.random
                env.step(np.random.uniform(-1, 1, 7))
    finally:
        env.close()


def test_property_samplers_count_and_openpi_seed():
    """libero_spatial task 4 opens a drawer at reset: each hard reset adds one more copy of that sampler,
    so reset k draws it k + 2 times. openpi's seed 7 through the preset."""
    split, task_id, trials = "libero_spatial", 4, (0, 1, 2, 3)
    rows, _ = published_loop(split, task_id, 7, trials, cameras=False)
    plan = R.plan_for(split, task_id, 7)
    assert list(plan.loads[:5]) == [1, 2, 3, 4, 5]
    official = R.compute_plan(str(T.task(split, task_id).bddl_file), 7, 3, method="official")
    assert np.array_equal(official.keys, plan.keys[:4]) and list(official.loads) == [1, 2, 3, 4]
    suite = make_suite("libero", protocol="openpi")
    env = suite.make_env(EnvConfig(cameras=()))
    try:
        for k in (3, 1):
            spec = spec_of(suite, split, task_id, k)
            assert spec.seed == 7
            env.reset(spec)
            assert_same_layout(snapshot(env._env.env), rows[k]["snap"], f"openpi trial {k}")
    finally:
        env.close()


def test_cache_is_reused_and_a_bad_file_is_ignored(official):
    split, task_id = TASKS[0]
    R._MEMO.clear()
    plan = R.plan_for(split, task_id, 0)  # written by the tests above
    files = sorted(R.cache_root().glob(f"{split}_t00_seed0_hard_n50_*.npz"))
    assert len(files) == 1
    assert np.array_equal(R._load(files[0], 50).keys, plan.keys)
    bad = files[0].with_name("bad.npz")
    bad.write_bytes(b"not a plan")
    assert R._load(bad, 50) is None


def test_a_reset_that_disagrees_with_the_plan_is_an_error():
    split, task_id = TASKS[0]
    plan = R.plan_for(split, task_id, 0)
    wrong = R.ResetPlan(keys=plan.keys[::-1].copy(), pos=plan.pos, has_gauss=plan.has_gauss, gauss=plan.gauss,
                        loads=plan.loads, method="official")
    suite = make_suite("libero")
    env = suite.make_env(EnvConfig(cameras=()))
    R._MEMO[(split, task_id, 0, True)] = wrong
    try:
        with pytest.raises(VlaBenchError, match="published loop"):
            env.reset(spec_of(suite, split, task_id, 1))
    finally:
        R._MEMO.pop((split, task_id, 0, True), None)
        env.close()


DDP_TRIALS = tuple(range(12))


@pytest.mark.parametrize("split,task_id", TASKS)
def test_udvla_ddp4_preset_matches_the_live_four_process_loop(split, task_id):
    """UD-VLA's documented evaluation (torchrun --nproc_per_node=4 evaluate_libero_emu_ddp.py): rank r builds
    its own env, env.seed(0), and runs trials r, r+4, r+8, ... The preset reproduces each trial's layout bit for
    bit, and it is not the single-process layout (trials 4..11 come out elsewhere)."""
    live = {}
    for rank in range(4):  # the four ranks, each its own env, run one after another here
        ks = DDP_TRIALS[rank::4]
        rows, _ = published_loop(split, task_id, 0, ks, cameras=False)
        live.update({k: row for k, row in zip(ks, rows)})
    suite = make_suite("libero", image_size=SIZE, protocol="udvla-ddp4")
    single = make_suite("libero", image_size=SIZE)
    assert suite.options()["world_size"] == 4
    assert suite.protocol(split).deviations == single.protocol(split).deviations == ("render_size=64",)
    assert suite.protocol(split).constants["world_size"] == 4
    assert "world_size" not in single.protocol(split).constants  # the single-process fingerprint is unchanged
    assert suite.protocol(split).fingerprint() != single.protocol(split).fingerprint()
    env = suite.make_env(EnvConfig(cameras=()))
    try:
        run(env, suite, split, task_id, DDP_TRIALS[::-1], live)  # any order, one worker
        moved = [k for k in DDP_TRIALS if not np.array_equal(
            snapshot(env._env.env)["body_pos"], live[k]["snap"]["body_pos"])]
        assert moved  # guard: the last trial run (0) differs from the others' layouts
    finally:
        env.close()
    assert np.array_equal(live[4]["snap"]["body_pos"], official_trial(split, task_id, 1)["body_pos"])


def official_trial(split, task_id, k):
    """Trial k of the single-process loop: rank r's (j+1)-th reset equals it when j = k."""
    rows, _ = published_loop(split, task_id, 0, range(k + 1), cameras=False)
    return rows[k]["snap"]


def test_world_size_is_checked_and_a_changed_one_is_a_deviation():
    with pytest.raises(VlaBenchError, match="world_size"):
        make_suite("libero", world_size=0)
    assert make_suite("libero", world_size=2).protocol("libero_goal").deviations == ("world_size=2",)
