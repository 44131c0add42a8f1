"""Simulator ground truth for privileged (scripted) policies: object/fixture poses, region sites, articulated
fixture joints with their handles, the goal and which of its predicates hold now."""
from __future__ import annotations

from typing import Any

import numpy as np


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]], dtype=np.float64)


_CORNERS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)


def _subtree_geoms(m, root: int) -> np.ndarray:
    inside = np.zeros(m.nbody, dtype=bool)
    inside[root] = True
    for b in range(root + 1, m.nbody):  # MuJoCo orders bodies parent-before-child
        inside[b] = inside[m.body_parentid[b]]
    collides = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
    return np.flatnonzero(inside[m.geom_bodyid] & collides)


def geom_points(m, d, root: int) -> np.ndarray:
    """World-frame corners of the local boxes of the collision geoms of a body's subtree."""
    pts = []
    for g in _subtree_geoms(m, root):
        centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        local = centre + _CORNERS * half
        pts.append(d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(pts) if pts else d.xpos[root][None].copy()


def boxes(m, d, root: int) -> tuple[np.ndarray, np.ndarray]:
    """(2, 3) [min, max] boxes around a body's collision geoms: world-aligned, and in the body's own frame."""
    pts = geom_points(m, d, root)
    local = (pts - d.xpos[root]) @ d.xmat[root].reshape(3, 3)
    return np.stack([pts.min(0), pts.max(0)]), np.stack([local.min(0), local.max(0)])


def _geom_box(m, d, g: int) -> np.ndarray:
    centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
    pts = d.geom_xpos[g] + (centre + _CORNERS * half) @ d.geom_xmat[g].reshape(3, 3).T
    return np.stack([pts.min(0), pts.max(0)])


def _ranges(obj, kind: str) -> list[float] | None:
    art = (getattr(obj, "object_properties", None) or {}).get("articulation", {})
    r = art.get(f"default_{kind}_ranges")
    return [float(x) for x in r] if r else None


def articulation(env, joint: str, owner: str) -> dict[str, Any]:
    """A fixture's slide/hinge joint: value, world axis and anchor, the owner's open/close/turn-on ranges,
    and its handle: the geoms of the moving body that stick out furthest along the opening direction
    (drawers) or rise highest (knobs), as a world box."""
    m, d = env.sim.model._model, env.sim.data._data
    jid = env.sim.model.joint_name2id(joint)
    body = int(m.jnt_bodyid[jid])
    xmat = d.xmat[body].reshape(3, 3)
    axis = xmat @ m.jnt_axis[jid]
    obj = env.fixtures_dict.get(owner) or env.objects_dict.get(owner)
    entry: dict[str, Any] = {
        "type": {2: "slide", 3: "hinge"}.get(int(m.jnt_type[jid]), "other"),
        "qpos": float(d.qpos[m.jnt_qposadr[jid]]),
        "axis": np.array(axis),
        "anchor": np.array(d.xpos[body] + xmat @ m.jnt_pos[jid]),
        "range": np.array(m.jnt_range[jid]),
        "owner": owner,
    }
    for kind in ("open", "close", "turnon", "turnoff"):
        entry[f"{kind}_ranges"] = _ranges(obj, kind)
    geoms = _subtree_geoms(m, body)
    if len(geoms):
        gb = np.stack([_geom_box(m, d, g) for g in geoms])
        if entry["type"] == "slide" and entry["open_ranges"]:
            u = axis * np.sign(np.mean(entry["open_ranges"]))  # the drawer moves by qpos * axis
            u = np.array([u[0], u[1], 0.0]) / (np.linalg.norm(u[:2]) + 1e-9)
            reach = np.max(gb @ u, axis=1)
            pick = reach >= reach.max() - 0.008
            entry["open_dir"] = u
        elif entry["type"] == "hinge" and not entry["turnon_ranges"] and entry["open_ranges"] and owner in env.obj_body_id:
            # a door: its handle sticks out furthest from the owner's body (front of a microwave)
            n = (gb[:, 0] + gb[:, 1]).mean(0) / 2 - d.xpos[env.obj_body_id[owner]]
            n = np.array([n[0], n[1], 0.0]) / (np.linalg.norm(n[:2]) + 1e-9)
            reach = np.max(gb @ n, axis=1)
            pick = reach >= reach.max() - 0.008
            entry["out_dir"] = n
            # the handle bar's centre: of the door's geoms, the one farthest from the hinge line (any angle)
            r = np.linalg.norm((d.geom_xpos[geoms] - entry["anchor"])[:, :2], axis=1)
            entry["handle_pos"] = np.array(d.geom_xpos[geoms[int(np.argmax(r))]])
        else:  # a knob: its highest part
            pick = gb[:, 1, 2] >= gb[:, 1, 2].max() - 0.012
        entry["handle"] = np.stack([gb[pick, 0].min(0), gb[pick, 1].max(0)])
        entry["box"] = np.stack([gb[:, 0].min(0), gb[:, 1].max(0)])
    return entry


def _side_entry(m, d, root: int, site: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """A region under a roof of its fixture (a shelf's compartment): the one horizontal direction (world,
    from outside into the region) along which nothing of the fixture stands between the region and the
    outside, and the middle of the free width across it at the region's centre (a microwave's cavity is not
    centred on its region); or None (open above, or not open on exactly one side)."""
    half = np.abs(site["xmat"]) @ site["size"]
    c = np.asarray(site["pos"])
    gb = np.stack([_geom_box(m, d, g) for g in _subtree_geoms(m, root)])
    if not len(gb):
        return None

    def blocked(p0, p1) -> bool:
        pts = p0 + np.linspace(0.0, 1.0, 40)[:, None] * (p1 - p0)
        inside = np.all((pts[:, None, :] > gb[None, :, 0] - 0.003) & (pts[:, None, :] < gb[None, :, 1] + 0.003), axis=2)
        return bool(inside.any())

    lo, hi = gb[:, 0].min(0), gb[:, 1].max(0)
    if not blocked(c, np.array([c[0], c[1], hi[2] + 0.01])):
        return None  # open above: put things in from above
    open_dirs = []
    for k in (0, 1):
        for sgn in (1.0, -1.0):
            end = c.copy()
            end[k] = (hi[k] if sgn > 0 else lo[k]) + sgn * 0.01
            if not blocked(c, end):
                u = np.zeros(3)
                u[k] = -sgn  # into the region
                open_dirs.append(u)
    if len(open_dirs) != 1:
        return None
    u = open_dirs[0]
    k = 1 if abs(u[0]) > 0.5 else 0  # the horizontal axis across u
    free = []
    for sgn in (1.0, -1.0):  # walk out from the centre across u until a geom of the fixture
        w = 0.0
        while w < 0.4:
            q = c.copy()
            q[k] += sgn * (w + 0.005)
            if np.any(np.all((q > gb[:, 0] - 0.001) & (q < gb[:, 1] + 0.001), axis=1)):
                break
            w += 0.005
        free.append(sgn * w)
    mid = c.copy()
    mid[k] += 0.5 * (free[0] + free[1])
    return u, mid


def privileged_state(env) -> dict[str, Any]:
    """``env`` is LIBERO's inner robosuite env (``ControlEnv.env``)."""
    sim, model = env.sim, env.sim.model
    objects: dict[str, Any] = {}
    articulations: dict[str, Any] = {}
    for name, body_id in env.obj_body_id.items():
        fixture = name in env.fixtures_dict
        obj = env.fixtures_dict[name] if fixture else env.objects_dict[name]
        aabb, local_aabb = boxes(model._model, sim.data._data, body_id)
        entry = {
            "pos": np.array(sim.data.body_xpos[body_id]),
            "quat": _xyzw(sim.data.body_xquat[body_id]),
            "is_fixture": fixture,
            "aabb": aabb,
            "local_aabb": local_aabb,
        }
        if not fixture:
            # a long handle (a frying pan's): a narrow geom far out from the body's origin
            m, d = model._model, sim.data._data
            geoms = _subtree_geoms(m, body_id)
            if len(geoms):
                r = np.linalg.norm((d.geom_xpos[geoms] - d.xpos[body_id])[:, :2], axis=1)
                g = int(geoms[int(np.argmax(r))])
                gb = _geom_box(m, d, g)
                if r.max() > 0.12 and np.min(gb[1, :2] - gb[0, :2]) < 0.05:
                    entry["handle"] = {"pos": np.array(d.geom_xpos[g]), "box": gb}
        joints = {}
        for j in getattr(obj, "joints", []) or []:
            try:
                joints[j] = float(sim.data.qpos[model.get_joint_qpos_addr(j)])
            except Exception:  # free joints have a 7-d address range; not needed here
                continue
            if fixture:
                articulations[j] = articulation(env, j, name)
        entry["joints"] = joints
        objects[name] = entry
    sites: dict[str, Any] = {}
    for name, site in env.object_sites_dict.items():
        try:
            sid = model.site_name2id(name)
        except Exception:
            continue
        sites[name] = {
            "pos": np.array(sim.data.site_xpos[sid]),
            "xmat": np.array(sim.data.site_xmat[sid]).reshape(3, 3),
            "size": np.array(model.site_size[sid]),
            "parent": getattr(site, "parent_name", None),
            "joints": list(getattr(site, "joints", None) or []),
        }
    for name, site in sites.items():
        parent = site["parent"]
        if parent in env.fixtures_dict and parent in env.obj_body_id and not site["joints"]:
            entry = _side_entry(model._model, sim.data._data, env.obj_body_id[parent], site)
            if entry is not None:
                site["side_entry"], site["side_mid"] = entry
    goal = [list(g) for g in env.parsed_problem["goal_state"]]
    robot = env.robots[0]
    left = sim.data.body_xpos[model.body_name2id("gripper0_leftfinger")]
    right = sim.data.body_xpos[model.body_name2id("gripper0_rightfinger")]
    axis = np.array(left - right)
    return {
        "objects": objects,
        "sites": sites,
        "goal": goal,
        "goal_holds": [bool(env._eval_predicate(g)) for g in goal],
        "articulations": articulations,
        "obj_of_interest": list(env.obj_of_interest),
        "eef_pos": np.array(sim.data.site_xpos[robot.eef_site_id]),
        "robot_base": np.array(sim.data.body_xpos[model.body_name2id(robot.robot_model.root_body)]),
        "finger_axis": axis / (np.linalg.norm(axis) + 1e-9),
        "finger_gap": float(np.linalg.norm(left - right)),
        "success": bool(env._check_success()),
    }
