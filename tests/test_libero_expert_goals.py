"""The LIBERO expert's goal families, one real short rollout each (physics only): open a drawer, push a plate,
turn a stove knob, close and open a microwave's hinged door, a two-predicate goal (turn the stove on, then put the moka pot on it),
an object slid sideways into a roofed compartment (a book onto a shelf's layer, a mug into a microwave), a
bottom drawer's low handle, a bowl dragged clear of an open drawer, a bottle pushed over in a drawer, a
book laid flat and slid under a shelf, and a bowl that slipped from the fingers into its drawer."""
from __future__ import annotations

import importlib.util

import pytest

if importlib.util.find_spec("robosuite") is None or importlib.util.find_spec("libero") is None:
    pytest.skip("LIBERO is not installed (pip install -e '.[libero]')", allow_module_level=True)
pytestmark = pytest.mark.libero

from vla_bench.registry import make_policy, make_suite  # noqa: E402
from vla_bench.suite import EnvConfig  # noqa: E402
from vla_bench.suites.libero import motions as M  # noqa: E402


@pytest.fixture(scope="module")
def suite():
    return make_suite("libero")


@pytest.fixture(scope="module")
def env(suite):
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    yield env
    env.close()


def _episode(suite, split, task, k):
    return next(e for e in suite.episodes(split)
                if e.init_state["task_id"] == task and e.init_state["init_state_index"] == k)


def _rollout(env, spec):
    policy = make_policy("libero-expert")
    obs = env.reset(spec)
    policy.reset(spec, env.action_spec)
    skills = None
    for _ in range(spec.max_steps):
        res = env.step(env.action_spec.validate(policy.act(obs))[0])
        skills = skills or [type(s).__name__ for s in policy.skills]
        obs = res.obs
        if res.done:
            break
    return res, obs, skills


@pytest.mark.parametrize("split,task,k,skills", [
    ("libero_goal", 0, 0, ["PullHandle"]),  # open the middle drawer of the cabinet
    ("libero_goal", 5, 2, ["PushObject"]),  # push the plate to the front of the stove
    ("libero_goal", 7, 0, ["TurnKnob"]),  # turn on the stove
    ("libero_10", 2, 0, ["TurnKnob", "PickPlace"]),  # turn on the stove and put the moka pot on it
    ("libero_90", 33, 0, ["PushDoor"]),  # close the microwave (a hinged door)
    ("libero_90", 35, 0, ["PullDoor"]),  # open the microwave by its handle bar
    ("libero_90", 86, 0, ["PickPlace"]),  # a book into a shelf's compartment, slid in from its open side
    ("libero_10", 9, 0, ["PickPlace", "PushDoor"]),  # a mug into the open microwave, then shut its door
    ("libero_90", 6, 0, ["PullHandle"]),  # a bottom drawer: its handle too low for the level hand, hooked
    ("libero_90", 29, 0, ["PickPlace"]),  # a bowl at an open drawer's front: dragged out from inside, then picked
    ("libero_90", 32, 0, ["PickPlace"]),  # the ketchup, too tall standing in the drawer: stood, pushed over
    ("libero_90", 89, 2, ["LayIn"]),  # a book under a shelf's 7 cm bottom layer: laid flat, slid in
    # the bowl slips from the fingers but lands in the drawer: let go and shut the drawer, not picked out again
    ("libero_10", 3, 5, ["PickPlace", "PushHandle"]),
], ids=["drawer", "push", "knob", "two-step", "door-close", "door-open", "shelf-side-entry", "microwave-in",
        "bottom-drawer", "drag-from-drawer", "topple-in-drawer", "lay-in-under-shelf", "slipped-but-landed"])
def test_expert_goal_family(suite, env, split, task, k, skills):
    spec = _episode(suite, split, task, k)
    res, obs, planned = _rollout(env, spec)
    assert planned == skills
    assert res.success and obs.privileged["success"] and all(obs.privileged["goal_holds"])


def test_plan_orders_open_before_placing_and_closing_last(suite, env):
    """In(bowl, drawer) with the drawer shut opens it first (after sliding the bowl out from under the drawer's
    path); Close comes after the placement."""
    obs = env.reset(_episode(suite, "libero_goal", 3, 0))  # open the top drawer and put the bowl inside
    from vla_bench.suites.libero.expert import plan_for

    plan = plan_for(obs.privileged["goal"], obs.privileged)
    assert [type(s).__name__ for s in plan] == ["Nudge", "PullHandle", "PickPlace"]
    assert plan[1].goal_index is None and plan[1].joint == "wooden_cabinet_1_top_level"
    p = dict(obs.privileged, goal=[["close", "wooden_cabinet_1_top_region"], ["in", "akita_black_bowl_1",
                                                                              "wooden_cabinet_1_top_region"]])
    assert [type(s).__name__ for s in plan_for(p["goal"], p)][-3:] == ["PullHandle", "PickPlace", "PushHandle"]
    art = obs.privileged["articulations"]["wooden_cabinet_1_top_level"]
    assert not M.joint_state_holds(art, "open")  # (LIBERO counts a drawer closed only at qpos > 0)
