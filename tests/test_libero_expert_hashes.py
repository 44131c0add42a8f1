"""The LIBERO expert's actions are pinned: three short rollouts (physics only) hash to the sha256 stored in
``tests/libero_expert_hashes.json`` (written by ``benchmarks/libero_expert_hashes.py``, which runs 16
episodes). A change that should not change behaviour (a refactor of ``suites/libero/motions.py``) keeps
them; one that does must say so and store the new hashes."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

if importlib.util.find_spec("robosuite") is None or importlib.util.find_spec("libero") is None:
    pytest.skip("LIBERO is not installed (pip install -e '.[libero]')", allow_module_level=True)
pytestmark = pytest.mark.libero

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STORED = json.loads((Path(__file__).with_name("libero_expert_hashes.json")).read_text())


def _script():
    spec = importlib.util.spec_from_file_location("libero_expert_hashes", ROOT / "benchmarks" / "libero_expert_hashes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def suite():
    return make_suite("libero")


@pytest.fixture(scope="module")
def env(suite):
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    yield env
    env.close()


# a knob (TurnKnob), a book laid flat and slid under a shelf (LayIn), a book slid sideways into a shelf's
# compartment (PickPlace's side entry)
@pytest.mark.parametrize("key", ["libero_goal:7:0", "libero_90:89:2", "libero_90:86:0"])
def test_expert_actions_unchanged(suite, env, key):
    split, task, k = key.split(":")
    spec = next(e for e in suite.episodes(split)
                if e.init_state["task_id"] == int(task) and e.init_state["init_state_index"] == int(k))
    rec = _script().rollout(env, make_policy("libero-expert"), spec)
    want = STORED[key]
    assert (rec["actions_sha256"], rec["steps"], rec["success"]) == (want["actions_sha256"], want["steps"],
                                                                      want["success"])
    assert rec["phases_sha256"] == want["phases_sha256"]
