"""LIBERO suite without the simulator: episode lists, protocol constants, bad input, process set-up."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("libero.libero.benchmark")
pytestmark = pytest.mark.libero

from vla_bench.registry import make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.libero import LiberoSuite  # noqa: E402
from vla_bench.suites.libero.env import quat2axisangle  # noqa: E402
from vla_bench.types import EpisodeSpec, VlaBenchError  # noqa: E402

FOUR = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


@pytest.fixture(scope="module")
def suite():
    return make_suite("libero")


def test_registry_builds_the_suite(suite):
    assert isinstance(suite, LiberoSuite)
    assert suite.default_split == "libero_spatial"
    assert suite.splits()[:5] == ["libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"]


@pytest.mark.parametrize("split", list(FOUR))
def test_episodes_ten_tasks_times_fifty_init_states(suite, split):
    eps = suite.episodes(split)
    tasks = suite.tasks(split)
    assert len(tasks) == 10 and len(set(tasks)) == 10
    assert len(eps) == 500
    assert len({e.episode_id for e in eps}) == 500
    for i, e in enumerate(eps):
        t, k = divmod(i, 50)  # task-major, init state k of task t
        assert e.index == i
        assert e.init_state == {"task_id": t, "init_state_index": k}
        assert e.episode_id == f"t{t:02d}_e{k:02d}"
        assert e.task == tasks[t] and e.subtasks == (tasks[t],)
        assert e.max_steps == FOUR[split] and e.seed == 0 and e.split == split  # env.seed(0): UD-VLA, OpenVLA
    assert EpisodeSpec.from_dict(eps[123].to_dict()) == eps[123]


def test_official_task_order_and_language(suite):
    spatial = suite.instructions("libero_spatial")
    assert spatial[2] == "pick up the black bowl from table center and place it on the plate"
    assert spatial[4] == "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate"
    assert suite.instructions("libero_object")[7] == "pick up the milk and place it in the basket"
    assert suite.instructions("libero_goal")[5] == "push the plate to the front of the stove"
    long_ = suite.instructions("libero_10")
    assert long_[0] == "put both the alphabet soup and the tomato sauce in the basket"
    assert suite.tasks("libero_10")[0].startswith("LIVING_ROOM_SCENE2_")
    assert long_[9] == "put the yellow and white mug in the microwave and close it"


def test_libero_90(suite):
    eps = suite.episodes("libero_90")
    assert len(suite.tasks("libero_90")) == 90 and len(eps) == 4500
    assert {e.max_steps for e in eps} == {400}


def test_init_states_are_the_official_arrays():
    from vla_bench.suites.libero import tasks as T

    states = T.init_states("libero_spatial", 0)
    assert states.shape == (50, 92) and states.dtype == np.float64
    assert T.init_states("libero_object", 3).shape == (50, 110)


def test_protocol_constants(suite):
    for split, limit in FOUR.items():
        p = suite.protocol(split)
        c = p.constants
        assert c["max_steps"] == limit
        assert c["num_steps_wait"] == 10 and c["wait_action"] == [0, 0, 0, 0, 0, 0, -1]
        assert c["render_size"] == 256 and c["image_flip"] == "rot180"
        assert c["cameras"] == ["agentview", "wrist"]
        assert c["env_seed"] == 0 and c["protocol"] == "openvla"
        assert c["num_init_states"] == 50 and c["task_order_index"] == 0
        assert c["episode_layout"].startswith("episode k = trial k of the published loop")
        assert c["hard_reset"] is True
        assert c["versions"]["robosuite"] == "1.4.0"
        assert p.deviations == () and p.version == "libero-trialk-2" and p.control_hz == 20
        assert len(p.asset_checksums) == 21 and "missing" not in p.asset_checksums.values()
    assert suite.protocol("libero_90").constants["max_steps"] == 400


def test_pixel_changing_options_are_deviations(suite):
    official = suite.protocol("libero_spatial")
    odd = LiberoSuite(image_size=224, hard_reset=False, env_seed=3).protocol("libero_spatial")
    assert odd.deviations == ("render_size=224", "soft_reset", "env_seed=3")
    assert odd.fingerprint() != official.fingerprint()
    assert LiberoSuite(env_seed=0).protocol("libero_spatial").deviations == ()  # OpenVLA's seed, the default
    assert LiberoSuite(env_seed=7).protocol("libero_spatial").deviations == ("env_seed=7",)  # not openvla's
    assert suite.options() == {"protocol": "openvla", "env_seed": 0, "image_size": 256, "hard_reset": True,
                                "world_size": 1}


def test_openpi_preset_seeds_7_and_is_its_own_protocol(suite):
    openpi = make_suite("libero", protocol="openpi")
    assert openpi.options() == {"protocol": "openpi", "env_seed": 7, "image_size": 256, "hard_reset": True,
                                "world_size": 1}
    assert {e.seed for e in openpi.episodes("libero_goal")} == {7}
    p, official = openpi.protocol("libero_goal"), suite.protocol("libero_goal")
    assert p.deviations == () and p.constants["protocol"] == "openpi" and p.constants["env_seed"] == 7
    assert p.fingerprint() != official.fingerprint()  # a report never merges the two
    assert make_suite("libero", protocol="openpi", env_seed=7).protocol("libero_goal").fingerprint() == p.fingerprint()
    assert make_suite("libero", protocol="openpi", env_seed=0).protocol("libero_goal").deviations == ("env_seed=0",)
    # What a run's manifest records (suite_options) rebuilds the same protocol.
    again = make_suite("libero", **openpi.options())
    assert again.protocol("libero_goal").fingerprint() == p.fingerprint()
    from vla_bench.registry import parse_options

    assert make_suite("libero", **parse_options(["protocol=openpi"])).options()["env_seed"] == 7
    with pytest.raises(VlaBenchError, match="protocol must be one of"):
        make_suite("libero", protocol="lerobot")


def test_bad_suite_input(suite):
    with pytest.raises(VlaBenchError, match="unknown split 'libero_100'"):
        suite.episodes("libero_100")
    with pytest.raises(VlaBenchError, match="unknown split"):
        suite.protocol("spatial")
    with pytest.raises(VlaBenchError, match="image_size"):
        LiberoSuite(image_size="big")
    with pytest.raises(VlaBenchError, match="no option"):
        make_suite("libero", size=3)


def test_bad_episode_input_is_caught_before_building_a_scene(suite):
    env = suite.make_env(EnvConfig(cameras=()))
    good = suite.episodes("libero_spatial")[0]
    import dataclasses

    cases = [
        ({"task_id": 10, "init_state_index": 0}, "task id 10 out of range"),
        ({"task_id": 0, "init_state_index": 50}, "init_state_index 50 out of range"),
        ({"task_id": 0}, "init_state_index"),
        ({"task_id": "0", "init_state_index": 0}, "task_id"),
    ]
    for init, msg in cases:
        with pytest.raises(VlaBenchError, match=msg):
            env.reset(dataclasses.replace(good, init_state=init))
    with pytest.raises(VlaBenchError, match="unknown split"):
        env.reset(dataclasses.replace(good, split="libero_xyz"))
    with pytest.raises(VlaBenchError, match="before reset"):
        env.step(np.zeros(7))
    with pytest.raises(VlaBenchError, match="unknown camera"):
        suite.make_env(EnvConfig(cameras=("frontview",)))
    assert env._env is None  # nothing was built


def test_axis_angle_follows_the_reference_formula():
    # Hand pointing down, w < 0: no sign canonicalisation, so the angle exceeds pi slightly.
    q = np.array([0.999, -0.027, -0.023, -0.006])
    q /= np.linalg.norm(q)
    aa = quat2axisangle(q)
    angle = 2 * np.arccos(q[3])
    assert np.allclose(aa, q[:3] / np.linalg.norm(q[:3]) * angle)
    assert np.linalg.norm(aa) > np.pi
    assert np.allclose(quat2axisangle([0, 0, 0, 1.0]), 0)


def test_listing_imports_no_simulator_and_import_writes_no_log():
    code = (
        "import sys, logging\n"
        "from vla_bench.registry import make_suite\n"
        "s = make_suite('libero')\n"
        "[s.episodes(x) for x in s.splits()]; s.protocol('libero_10')\n"
        "assert not any(m in sys.modules for m in ('mujoco', 'robosuite')), 'listing imported the simulator'\n"
        "from vla_bench.suites.libero.runtime import import_libero_envs\n"
        "import_libero_envs()\n"
        "import robosuite.macros as m\n"
        "assert m.FILE_LOGGING_LEVEL is None\n"
        "log = logging.getLogger('robosuite_logs')\n"
        "assert not any(isinstance(h, logging.FileHandler) for h in log.handlers), log.handlers\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "No private macro file" not in out.stderr
