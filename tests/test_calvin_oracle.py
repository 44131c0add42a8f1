"""CALVIN task oracle on real PyBullet states: joints set, blocks teleported, real grasps by the Panda."""
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")
os.environ.setdefault("VLA_BENCH_ASSETS", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "assets"))

from vla_bench.suites.calvin import oracle, sequences  # noqa: E402
from vla_bench.suites.calvin.sim import CalvinSim  # noqa: E402
from vla_bench.types import VlaBenchError  # noqa: E402

pytestmark = pytest.mark.calvin

COND = {"led": 0, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "slider_right",
        "blue_block": "table", "pink_block": "table", "grasped": 0}


@pytest.fixture(scope="module")
def sim():
    s = CalvinSim("D", cameras=())
    yield s
    s.close()


def reset(sim, **changes):
    robot_obs, scene_obs = sequences.condition_to_obs({**COND, **changes})
    sim.reset(robot_obs, scene_obs)
    return sim.get_info()


def idle(sim, n=5, gripper=1):
    for _ in range(n):
        sim.step(np.array([0, 0, 0, 0, 0, 0, gripper], dtype=float), render=False)
    return sim.get_info()


def goto(sim, pos, gripper, n):
    for _ in range(n):
        sim.step((np.asarray(pos, dtype=float), sim.target_orn, gripper), render=False)


def block_pos(info, name):
    return np.array(info["scene_info"]["movable_objects"][name]["current_pos"])


def grasp_and_lift(sim, name, above=0.05, lift=0.08):
    """A real top-down grasp with absolute actions: above, down, close, up."""
    b = block_pos(sim.get_info(), name)
    goto(sim, b + [0, 0, above], 1, 40)
    goto(sim, b, 1, 30)
    goto(sim, b, -1, 15)
    goto(sim, b + [0, 0, lift], -1, 30)
    return sim.get_info()


def teleport(sim, name, pos, yaw=None):
    uid = sim.blocks[name]
    cur_pos, cur_orn = sim.p.getBasePositionAndOrientation(uid)
    orn = cur_orn if yaw is None else sim.p.getQuaternionFromEuler([0, 0, yaw])
    sim.p.resetBasePositionAndOrientation(uid, pos, orn)


def test_all_34_tasks_load_from_yaml():
    tasks = oracle.load_tasks()
    assert list(tasks) == list(sequences.TASK_ORDER)
    with pytest.raises(VlaBenchError, match="unknown CALVIN task"):
        oracle.task_achieved("fly_away", {}, {})


def test_doors(sim):
    start = reset(sim, slider="right", drawer="closed")
    sim.p.resetJointState(sim.table, sim.joint_index["base__drawer"], 0.2)
    sim.p.resetJointState(sim.table, sim.joint_index["base__slide"], 0.2)
    end = idle(sim, 2)
    got = oracle.achieved_tasks(start, end)
    assert {"open_drawer", "move_slider_left"} <= got
    assert not got & {"close_drawer", "move_slider_right"}
    assert oracle.achieved_tasks(end, start) >= {"close_drawer", "move_slider_right"}
    # a small move is not enough (thresholds 0.12 / 0.15)
    sim.p.resetJointState(sim.table, sim.joint_index["base__drawer"], 0.3 - 0.2)
    assert not oracle.task_achieved("open_drawer", start, idle(sim, 1))


def test_lights_via_button_and_switch(sim):
    start = reset(sim, led=0, lightbulb=0)
    # switch: pushed past 0.044 it stays there (velocity motor) and the next step turns the bulb on
    sim.p.resetJointState(sim.table, sim.joint_index["base__switch"], 0.088)
    end = idle(sim, 1)
    assert end["scene_info"]["lights"]["lightbulb"]["logical_state"] == 1
    assert oracle.task_achieved("turn_on_lightbulb", start, end)
    assert not oracle.task_achieved("turn_off_lightbulb", start, end)
    # button: the spring returns a 0.015 press within one step, so no toggle (spec §2.5) ...
    sim.p.resetJointState(sim.table, sim.joint_index["base__button"], 0.015)
    assert idle(sim, 1)["scene_info"]["lights"]["led"]["logical_state"] == 0
    # ... but a press held through the scene update toggles the LED (latching)
    sim.p.resetJointState(sim.table, sim.joint_index["base__button"], 0.02)
    sim.p.setJointMotorControl2(sim.table, sim.joint_index["base__button"], sim.p.POSITION_CONTROL,
                                targetPosition=0.02, force=100)
    on = idle(sim, 3)
    assert on["scene_info"]["lights"]["led"]["logical_state"] == 1  # held down: toggled once, not every step
    assert oracle.task_achieved("turn_on_led", start, on)
    sim.p.setJointMotorControl2(sim.table, sim.joint_index["base__button"], sim.p.POSITION_CONTROL,
                                targetPosition=0, force=4)  # restore the upstream spring
    idle(sim, 5)
    sim.p.resetJointState(sim.table, sim.joint_index["base__button"], 0.02)
    sim._update_scene()
    off = sim.get_info()
    assert oracle.task_achieved("turn_off_led", on, off) and not oracle.task_achieved("turn_on_led", on, off)


def test_rotate_and_push(sim):
    start = reset(sim)
    p0 = block_pos(start, "block_blue")
    yaw0 = sim.p.getEulerFromQuaternion(start["scene_info"]["movable_objects"]["block_blue"]["current_orn"])[2]
    teleport(sim, "block_blue", p0, yaw0 + np.pi / 2)
    end = idle(sim, 3)
    got = oracle.achieved_tasks(start, end)
    assert "rotate_blue_block_left" in got and "rotate_blue_block_right" not in got
    assert "rotate_pink_block_left" not in got
    teleport(sim, "block_blue", p0, yaw0 - np.pi / 2)
    assert oracle.achieved_tasks(start, idle(sim, 3)) & {"rotate_blue_block_left", "rotate_blue_block_right"} \
        == {"rotate_blue_block_right"}

    start = reset(sim)
    p0 = block_pos(start, "block_pink")
    teleport(sim, "block_pink", p0 - [0.15, 0, 0])
    end = idle(sim, 3)
    got = oracle.achieved_tasks(start, end)
    assert "push_pink_block_left" in got and "push_pink_block_right" not in got
    assert "rotate_pink_block_left" not in got  # moved more than 0.1 m


def test_lift_table_and_slider_with_real_grasp(sim):
    start = reset(sim)
    end = grasp_and_lift(sim, "block_blue", above=0.1, lift=0.1)
    got = oracle.achieved_tasks(start, end)
    assert "lift_blue_block_table" in got
    assert "lift_blue_block_slider" not in got and "lift_blue_block_drawer" not in got

    start = reset(sim)  # red in the open right compartment of the cabinet (door at "left")
    end = grasp_and_lift(sim, "block_red", above=0.05, lift=0.06)
    got = oracle.achieved_tasks(start, end)
    assert "lift_red_block_slider" in got and "lift_red_block_table" not in got


def test_place_in_slider_and_drawer(sim):
    reset(sim)
    held = grasp_and_lift(sim, "block_blue", above=0.1, lift=0.1)
    assert {c[2] for c in held["robot_info"]["contacts"]} == {sim.blocks["block_blue"]}
    teleport(sim, "block_blue", sequences.SLIDER_LEFT_POS)  # the left compartment (door at 0.28 moved)
    end = idle(sim, 10, gripper=1)
    got = oracle.achieved_tasks(held, end)
    assert "place_in_slider" in got and "place_in_drawer" not in got

    reset(sim)
    held = grasp_and_lift(sim, "block_blue", above=0.1, lift=0.1)
    teleport(sim, "block_blue", [0.18, -0.32, 0.40])  # above the open drawer's floor
    end = idle(sim, 15, gripper=1)
    got = oracle.achieved_tasks(held, end)
    assert "place_in_drawer" in got and "place_in_slider" not in got


def test_push_into_drawer_and_lift_from_drawer(sim):
    start = reset(sim)
    teleport(sim, "block_pink", [0.18, -0.32, 0.40])
    in_drawer = idle(sim, 15)
    assert oracle.task_achieved("push_into_drawer", start, in_drawer)
    assert not oracle.task_achieved("push_into_drawer", in_drawer, idle(sim, 2))  # already in the drawer
    end = grasp_and_lift(sim, "block_pink", above=0.1, lift=0.1)
    got = oracle.achieved_tasks(in_drawer, end)
    assert "lift_pink_block_drawer" in got and "lift_pink_block_table" not in got


def test_stack_and_unstack(sim):
    start = reset(sim)
    base = block_pos(start, "block_pink")
    teleport(sim, "block_blue", base + [0, 0, 0.045], yaw=1.57)
    stacked = idle(sim, 20)
    blue_bodies = {c[2] for c in stacked["scene_info"]["movable_objects"]["block_blue"]["contacts"]}
    assert blue_bodies == {sim.blocks["block_pink"]}
    got = oracle.achieved_tasks(start, stacked)
    assert "stack_block" in got and "unstack_block" not in got
    teleport(sim, "block_blue", block_pos(start, "block_blue"))
    end = idle(sim, 5)
    got = oracle.achieved_tasks(stacked, end)
    assert "unstack_block" in got and "stack_block" not in got
