"""The CALVIN task oracle (spec §5): pure predicates over (start_info, end_info) for all 34 tasks.

Task -> (predicate, parameters) comes from ``conf/tasks/new_playtable_tasks.yaml``. The info dicts have the
layout of ``CalvinSim.get_info()`` (= upstream ``env.get_info()``). Upstream quirks are kept on purpose
(e.g. push_into_drawer's robot condition that never triggers). No simulator import (SciPy only).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from vla_bench.types import VlaBenchError


def _bodies(contacts) -> set:
    return {c[2] for c in contacts}


def _pairs(contacts) -> set:
    return {(c[2], c[4]) for c in contacts}


def _robot_uid(info) -> int:
    return info["robot_info"]["uid"]


def _obj(info, name):
    return info["scene_info"]["movable_objects"][name]


def _fixed(info, name):
    return info["scene_info"]["fixed_objects"][name]


def rotate_object(start, end, obj, degrees, x_y_threshold=30, z_threshold=180, movement_threshold=0.1):
    s, e = _obj(start, obj), _obj(end, obj)
    rel = Rotation.from_quat(e["current_orn"]) * Rotation.from_quat(s["current_orn"]).inv()
    x, y, z = rel.as_euler("xyz", degrees=True)
    if np.linalg.norm(np.asarray(e["current_pos"]) - np.asarray(s["current_pos"])) > movement_threshold:
        return False
    if len(_bodies(e["contacts"]) - {_robot_uid(end)}) == 0:
        return False
    z_ok = degrees < z < z_threshold if degrees > 0 else degrees > z > -z_threshold
    return bool(z_ok and abs(x) < x_y_threshold and abs(y) < x_y_threshold)


def push_object(start, end, obj, x_direction, y_direction):
    s, e = _obj(start, obj), _obj(end, obj)
    rid = _robot_uid(start)
    sc = {p for p in _pairs(s["contacts"]) if p[0] != rid}
    ec = {p for p in _pairs(e["contacts"]) if p[0] != rid}
    if not sc or not ec or not sc <= ec:
        return False
    dx = e["current_pos"][0] - s["current_pos"][0]
    dy = e["current_pos"][1] - s["current_pos"][1]
    if x_direction > 0:
        return bool(dx > x_direction)
    if x_direction < 0:
        return bool(dx < x_direction)
    if y_direction > 0:
        return bool(dy > y_direction)
    if y_direction < 0:
        return bool(dy < y_direction)
    return False


def move_door_rel(start, end, joint_name, threshold):
    delta = (end["scene_info"]["doors"][joint_name]["current_state"]
             - start["scene_info"]["doors"][joint_name]["current_state"])
    return bool(0 < threshold < delta or 0 > threshold > delta)


def lift_object(start, end, obj, z_direction, surface_body=None, surface_link=None):
    s, e = _obj(start, obj), _obj(end, obj)
    end_bodies = _bodies(e["contacts"])
    surface_ok = True
    if surface_body is not None:
        table = _fixed(start, surface_body)
        link = table["links"][surface_link] if surface_link is not None else -1
        surface_ok = (table["uid"], link) in _pairs(s["contacts"])
    rid = _robot_uid(end)
    dz = e["current_pos"][2] - s["current_pos"][2]
    return bool(dz > z_direction and rid in end_bodies and len(end_bodies) == 1 and surface_ok)


def place_object(start, end, dest_body, dest_link=None):
    robot_start = _bodies(start["robot_info"]["contacts"])
    robot_end = _bodies(end["robot_info"]["contacts"])
    if len(robot_start) != 1:
        return False
    (uid,) = robot_start
    if uid in robot_end:
        return False
    names = [n for n, o in start["scene_info"]["movable_objects"].items() if o["uid"] == uid]
    if len(names) != 1:
        return False
    if _bodies(_obj(start, names[0])["contacts"]) != {_robot_uid(start)}:
        return False
    table = _fixed(end, dest_body)
    link = table["links"][dest_link] if dest_link is not None else -1
    return (table["uid"], link) in _pairs(_obj(end, names[0])["contacts"])


def push_object_into(start, end, objs, src_body, src_link, dest_body, dest_link):
    src, dst = _fixed(start, src_body), _fixed(end, dest_body)
    src_pair = (src["uid"], src["links"][src_link])
    dst_pair = (dst["uid"], dst["links"][dest_link])
    for obj in objs:
        sc = _pairs(_obj(start, obj)["contacts"])
        ec = _pairs(_obj(end, obj)["contacts"])
        # Upstream also tests the robot uid against these (uid, link) pairs, which never matches: no robot rule.
        if len(sc) == 1 and src_pair in sc and dst_pair in ec:
            return True
    return False


def toggle_light(start, end, light, start_state, end_state):
    return bool(start["scene_info"]["lights"][light]["logical_state"] == start_state
                and end["scene_info"]["lights"][light]["logical_state"] == end_state)


def _block_uids(info) -> set:
    return {o["uid"] for o in info["scene_info"]["movable_objects"].values()}


def stack_objects(start, end, max_vel=1):
    uids = _block_uids(start)
    for name in start["scene_info"]["movable_objects"]:
        s, e = _obj(start, name), _obj(end, name)
        sb, eb = _bodies(s["contacts"]), _bodies(e["contacts"])
        slow = all(abs(v) < max_vel for v in (*e["current_lin_vel"], *e["current_ang_vel"]))
        if not (sb & uids) and (eb & uids) and not (eb - uids) and slow:
            return True
    return False


def unstack_objects(start, end, max_vel=1):
    uids = _block_uids(start)
    for name in start["scene_info"]["movable_objects"]:
        s, e = _obj(start, name), _obj(end, name)
        sb, eb = _bodies(s["contacts"]), _bodies(e["contacts"])
        slow = all(abs(v) < max_vel for v in (*s["current_lin_vel"], *s["current_ang_vel"]))
        if (sb & uids) and not (sb - uids) and not (eb & uids) and slow:
            return True
    return False


PREDICATES = {
    "rotate_object": rotate_object, "push_object": push_object, "move_door_rel": move_door_rel,
    "lift_object": lift_object, "place_object": place_object, "push_object_into": push_object_into,
    "toggle_light": toggle_light, "stack_objects": stack_objects, "unstack_objects": unstack_objects,
}


@lru_cache(maxsize=4)
def load_tasks(path: str | None = None) -> dict[str, tuple]:
    """{task: (predicate name, *args)} in YAML order, from ``conf/tasks/new_playtable_tasks.yaml``."""
    if path is None:
        from vla_bench.suites.calvin.assets import calvin_root

        path = str(calvin_root() / "conf" / "tasks" / "new_playtable_tasks.yaml")
    tasks = yaml.safe_load(Path(path).read_text())["tasks"]
    out = {}
    for name, spec in tasks.items():
        if spec[0] not in PREDICATES:
            raise VlaBenchError(f"CALVIN task {name!r} uses unknown predicate {spec[0]!r} in {path}")
        out[name] = (spec[0], *spec[1:])
    return out


def task_achieved(task: str, start_info: dict, end_info: dict, tasks: dict | None = None) -> bool:
    """True if ``task``'s predicate holds between the two info dicts."""
    tasks = tasks or load_tasks()
    if task not in tasks:
        raise VlaBenchError(f"unknown CALVIN task {task!r}; known: {', '.join(tasks)}")
    fn, *args = tasks[task]
    return bool(PREDICATES[fn](start_info, end_info, *args))


def achieved_tasks(start_info: dict, end_info: dict, subset=None, tasks: dict | None = None) -> set[str]:
    """The set of tasks (of ``subset``, default all 34) achieved between start and end (upstream
    ``get_task_info_for_set``)."""
    tasks = tasks or load_tasks()
    names = tasks if subset is None else subset
    return {t for t in names if task_achieved(t, start_info, end_info, tasks)}
