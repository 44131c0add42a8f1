"""A privileged scripted expert for LIBERO's pick-and-place tasks, through the 7-d OSC delta interface.

It reads object, fixture and region poses from ``Observation.privileged`` and the hand pose from
``Observation.state``, and runs a closed-loop pick-and-place state machine: align above the grasp point,
descend, close, lift, carry over the destination, lower, release, retreat. Goals it handles: one
``on(object, object_or_region)`` or ``in(object, region)`` predicate (all of libero_spatial and
libero_object, and libero_goal tasks 1, 2, 4, 6, 8, 9).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vla_bench.policy import BasePolicy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE: metres / radians per action unit
OPEN, CLOSE, HOLD = -1.0, 1.0, 0.0  # HOLD: the finger command stays where it is
PRECLOSE_STEPS = 5  # finger command -1 -> +0.25: fingertips settle about 5 cm apart
MAX_OPENING = 0.075  # usable finger opening of the Panda gripper (m)
CLOSED_ON_NOTHING = 0.003
MAX_ATTEMPTS = 4
FINGER_REACH = 0.048  # fingertip distance from the hand centre when open  # finger joint gap (m) below which the hand holds nothing
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass
class Plan:
    obj: str
    dest: str
    relation: str  # "on" | "in"


def plan_for(goal: list[list[str]]) -> Plan | None:
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("on", "in"):
        return None
    rel, obj, dest = goal[0]
    return Plan(obj=obj, dest=dest, relation=rel)


def above_point(g: dict, eef: np.ndarray | None = None) -> np.ndarray:
    if "above" not in g:
        above = g["point"] + np.array([0, 0, 0.08])
        above[2] = max(above[2], min(eef[2], g["point"][2] + 0.2))
        g["above"] = above
    return g["above"]


def _hand_rotation(finger_axis: np.ndarray) -> np.ndarray:
    """Hand frame pointing down with its finger (closing) axis along the given horizontal direction."""
    y = np.array([finger_axis[0], finger_axis[1], 0.0])
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, DOWN), y, DOWN])


class LiberoExpertPolicy(BasePolicy):
    """Scripted expert (``libero-expert``). ``on_unsupported``: "error" raises at reset for a goal it cannot
    do; "hold" keeps the arm still (the episode then fails on its step limit)."""

    name = "libero-expert"
    privileged = True
    cameras: tuple[str, ...] | None = ()

    def __init__(self, gain: float = 2.0, on_unsupported: str = "error", preclose: bool = False):
        if on_unsupported not in ("error", "hold"):
            raise VlaBenchError(f"libero-expert: on_unsupported must be 'error' or 'hold', got {on_unsupported!r}")
        self.preclose = bool(preclose)
        self.gain = float(gain)
        self.on_unsupported = on_unsupported
        self.plan: Plan | None = None

    # -- episode ---------------------------------------------------------------------------------
    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        if action_spec.dim != 7:
            raise VlaBenchError(f"libero-expert drives LIBERO's 7-d OSC actions, got an action spec of dim {action_spec.dim}")
        self.plan = None
        self.phase = "start"
        self.t_phase = 0
        self.attempts = 0
        self.grasp: dict[str, Any] = {}

    def _set(self, phase: str) -> None:
        self.phase, self.t_phase = phase, 0

    def act(self, obs: Observation) -> np.ndarray:
        p = obs.privileged
        if p is None:
            raise VlaBenchError("libero-expert is privileged: build the env with EnvConfig(privileged=True)")
        if self.plan is None and self.phase == "start":
            self.plan = plan_for(p["goal"])
            if self.plan is None and self.on_unsupported == "error":
                raise VlaBenchError(f"libero-expert cannot do the goal {p['goal']} (task {self.episode.task})")
            self._set("align" if self.plan else "hold")
        self.t_phase += 1
        self._finger_gap = float(obs.state["robot0_gripper_qpos"][0] - obs.state["robot0_gripper_qpos"][1])
        eef = np.asarray(obs.state["robot0_eef_pos"], dtype=np.float64)
        rot = Rotation.from_quat(obs.state["robot0_eef_quat"]).as_matrix()
        if self.phase == "hold":
            return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
        return self._step(p, eef, rot)

    # -- geometry --------------------------------------------------------------------------------
    def _grasp_pose(self, p, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grasp point (eef target) and finger axis for the object to pick."""
        o = p["objects"][self.plan.obj]
        lo, hi = o["aabb"]
        llo, lhi = o["local_aabb"]
        extent = lhi - llo
        body = Rotation.from_quat(o["quat"]).as_matrix()
        current = rot[:, 1]
        centre = (lo + hi) / 2
        height = hi[2] - lo[2]
        if min(extent[0], extent[1]) > MAX_OPENING:  # wide and round (bowls): pinch the rim
            # retries try the wall a quarter turn round, then the opposite sides (walls of a drawer, ...)
            inside = any(f["is_fixture"] and np.all(centre > f["aabb"][0]) and np.all(centre < f["aabb"][1])
                         for f in p["objects"].values())  # in a drawer: its front and the cabinet block one axis
            turn, flip = [(0, 1), (1, 1), (0, -1), (1, -1)][(self.attempts + int(inside)) % 4]
            axis = current if not turn else np.array([-current[1], current[0], 0.0])
            radius = 0.5 * min(extent[0], extent[1]) - 0.012
            # in the bowl's own frame, so a tilted bowl (e.g. resting on a ramekin) is pinched at its wall
            u = body.T @ np.array([axis[0], axis[1], 0.0])
            u[2] = 0.0
            u /= np.linalg.norm(u) + 1e-9
            rim = np.array([(llo[0] + lhi[0]) / 2, (llo[1] + lhi[1]) / 2, lhi[2] - 0.015])
            points = {s: np.asarray(o["pos"]) + body @ (rim + s * radius * u) for s in (1.0, -1.0)}
            if body[2, 2] < 0.995:  # tilted: take the raised side, where the inner finger has room
                side = flip * (1.0 if points[1.0][2] >= points[-1.0][2] else -1.0)
            else:
                side = flip * self._clear_side(p, centre, axis, radius)
            point = points[side]
            if self.preclose:  # narrow the fingers so the inner one clears the bowl's floor
                self.grasp["preclose"] = PRECLOSE_STEPS
        else:  # close across the narrower horizontal side of the object's own box
            short = 0 if extent[0] <= extent[1] else 1
            axis = body[:, short]
            point = centre.copy()
            point[2] = max(lo[2] + 0.5 * height, hi[2] - 0.03) if height > 0.05 else lo[2] + 0.6 * height
        axis = np.array([axis[0], axis[1], 0.0])
        axis /= np.linalg.norm(axis) + 1e-9
        if axis @ current < 0:  # the two fingers are symmetric: turn the shorter way
            axis = -axis
        return point, axis

    def _clear_side(self, p, centre, axis, radius) -> float:
        """The side (+1/-1 along the finger axis) whose outer fingertip is farther from everything else."""
        best, best_gap = 1.0, -np.inf
        for side in (1.0, -1.0):
            tip = centre + side * (radius + FINGER_REACH) * axis
            gap = np.inf
            for name, o in p["objects"].items():
                lo, hi = o["aabb"]
                if name == self.plan.obj or (o["is_fixture"] and np.all(centre > lo) and np.all(centre < hi)):
                    continue  # the object itself, or the fixture it sits in (a drawer)
                gap = min(gap, float(np.linalg.norm(np.maximum(0, np.maximum(lo[:2] - tip[:2], tip[:2] - hi[:2])))))
            if gap > best_gap + 1e-6:
                best, best_gap = side, gap
        return best

    def _destination(self, p) -> tuple[np.ndarray, float]:
        """(x, y, z) to put the object's centre over, and the height its bottom must clear."""
        dest = self.plan.dest
        if dest in p["objects"]:
            lo, hi = p["objects"][dest]["aabb"]
            return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]]), float(hi[2])
        site = p["sites"][dest]
        pos = site["pos"]
        parent = p["objects"].get(site["parent"]) if site.get("parent") else None
        if self.plan.relation == "in" and parent is not None:
            return pos, float(parent["aabb"][1][2])  # drop in from above the rim
        top = float(pos[2] + site["size"][2])
        if parent is not None:
            top = max(top, float(parent["aabb"][1][2]) if self.plan.relation == "in" else top)
        return pos, top

    # -- control ---------------------------------------------------------------------------------
    def _move(self, eef, rot, target, axis, grip, max_speed: float = 1.0) -> np.ndarray:
        dpos = np.clip(self.gain * (target - eef) / POS_SCALE, -max_speed, max_speed)
        err = Rotation.from_matrix(_hand_rotation(axis) @ rot.T).as_rotvec()
        drot = np.clip(self.gain * err / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([dpos, drot, [grip]])

    def _step(self, p, eef, rot) -> np.ndarray:
        plan, g = self.plan, self.grasp
        o = p["objects"][plan.obj]
        obj_pos = np.asarray(o["pos"])
        if self.phase == "align":
            if not g:
                point, axis = self._grasp_pose(p, rot)
                g.update(point=point, axis=axis)
            above = above_point(g, eef)
            err = np.linalg.norm((above - eef)[:2])
            yaw_err = abs(np.arctan2(np.cross(rot[:, 1], g["axis"])[2], rot[:, 1] @ g["axis"]))
            if (err < 0.01 and yaw_err < 0.08) or self.t_phase > 80:
                self._set("preclose" if g.get("preclose") else "descend")
            return self._move(eef, rot, above, g["axis"], OPEN)
        if self.phase == "preclose":
            if self.t_phase >= g["preclose"]:
                self._set("descend")
            return self._move(eef, rot, above_point(g), g["axis"], CLOSE)
        if self.phase == "descend":
            g.setdefault("z_hist", []).append(eef[2])
            stalled = len(g["z_hist"]) > 8 and g["z_hist"][-8] - eef[2] < 0.004
            if stalled and eef[2] - g["point"][2] > 0.015:  # resting on something: try another grasp
                return self._retry(eef, rot)
            if np.linalg.norm(g["point"] - eef) < 0.008 or self.t_phase > 40 or stalled:
                self._set("close")
            return self._move(eef, rot, g["point"], g["axis"], HOLD if g.get("preclose") else OPEN, max_speed=0.6)
        if self.phase == "close":
            if self.t_phase >= 12:
                g["offset"] = eef - obj_pos  # hand-to-object offset, kept while carrying
                g["bottom_gap"] = obj_pos[2] - o["aabb"][0][2]
                self._set("lift")
            return self._move(eef, rot, g["point"], g["axis"], CLOSE)
        dest, clear = self._destination(p)
        if "lift_z" not in g:
            hand_to_bottom = eef[2] - float(o["aabb"][0][2])
            g["lift_z"] = max(clear + 0.06 + hand_to_bottom, g["point"][2] + 0.10)
        lift_z = g["lift_z"]
        if self.phase in ("lift", "carry", "lower") and not self._holding(p, eef):
            return self._retry(eef, rot)
        if self.phase == "lift":
            target = np.array([eef[0], eef[1], lift_z]) if self.t_phase > 1 else g["point"] + [0, 0, 0.1]
            g.setdefault("lift_xy", eef[:2].copy())
            target[:2] = g["lift_xy"]
            if eef[2] > lift_z - 0.015 or self.t_phase > 50:
                self._set("carry")
            return self._move(eef, rot, target, g["axis"], CLOSE)
        offset = eef - obj_pos  # follow the object as it sits in the hand now
        over = np.array([dest[0] + offset[0], dest[1] + offset[1], lift_z])
        if self.phase == "carry":
            if np.linalg.norm((over - eef)[:2]) < 0.01 or self.t_phase > 80:
                self._set("lower")
            return self._move(eef, rot, over, g["axis"], CLOSE)
        if self.phase == "lower":
            bottom = float(o["aabb"][0][2])
            release_z = eef[2] - (bottom - (clear + 0.02))
            target = np.array([over[0], over[1], min(release_z, lift_z)])
            g.setdefault("lower_hist", []).append(eef[2])
            stalled = len(g["lower_hist"]) > 6 and g["lower_hist"][-6] - eef[2] < 0.003
            if abs(bottom - (clear + 0.02)) < 0.008 or self.t_phase > 40 or stalled:
                self._set("release")
            return self._move(eef, rot, target, g["axis"], CLOSE)
        if self.phase == "release":
            if self.t_phase >= 10:
                self._set("retreat")
            return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=np.float64)
        # retreat: up and away; if the goal is not met the object fell badly: try again
        if self.t_phase > 15 and not p["success"]:
            self.grasp = {}
            self.attempts += 1
            self._set("align" if self.attempts < MAX_ATTEMPTS else "hold")
        return self._move(eef, rot, eef + np.array([0, 0, 0.1]), g.get("axis", rot[:, 1]), OPEN)

    def _holding(self, p, eef) -> bool:
        drift = np.linalg.norm(eef - np.asarray(p["objects"][self.plan.obj]["pos"]) - self.grasp["offset"])
        return bool(drift < 0.03 and self._finger_gap > CLOSED_ON_NOTHING)

    def _retry(self, eef, rot) -> np.ndarray:
        self.attempts += 1
        self.grasp = {}
        self._set("align" if self.attempts < MAX_ATTEMPTS else "hold")
        return self._move(eef, rot, eef + np.array([0, 0, 0.05]), rot[:, 1], OPEN)
