"""A privileged scripted expert for the four SimplerEnv-WidowX tasks ("simpler-expert").

Reads object and gripper poses from ``obs.privileged`` and drives the same 7-d delta-pose action a learned
policy emits: top-down pick (gripper yawed across the object's long axis), lift, carry, lower, release, back off.
Deltas are taken against the controller's own target pose (what ManiSkill adds the action to), and a phase
ends when the measured gripper pose has caught up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vla_bench.policy import BasePolicy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

OPEN, CLOSE = 1.0, -1.0


@dataclass(frozen=True)
class Params:
    grasp_dz: float  # gripper point height above the source centre when closing
    place_dz: float  # source centre height above the target top when releasing
    lift: float  # carry height above the table / sink
    hover: float = 0.06  # approach height above the grasp point


PARAMS = {
    "PutSpoonOnTableClothInScene-v1": Params(grasp_dz=-0.005, place_dz=0.03, lift=0.06),
    "PutCarrotOnPlateInScene-v1": Params(grasp_dz=0.0, place_dz=0.03, lift=0.06),
    "StackGreenCubeOnYellowCubeBakedTexInScene-v1": Params(grasp_dz=0.0, place_dz=0.02, lift=0.06),
    "PutEggplantInBasketScene-v1": Params(grasp_dz=0.0, place_dz=0.05, lift=0.12),
}


def _rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _wrap(a: float, period: float) -> float:
    return (a + period / 2) % period - period / 2


class SimplerExpertPolicy(BasePolicy):
    name = "simpler-expert"
    privileged = True
    cameras: tuple[str, ...] | None = ()  # state only; the runner may still render for videos

    def __init__(self, max_step: float = 0.03, max_yaw_step: float = 0.3, tolerance: float = 0.012):
        self.max_step, self.max_yaw_step, self.tolerance = max_step, max_yaw_step, tolerance

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        if episode.task not in PARAMS:
            raise VlaBenchError(f"simpler-expert: no script for task {episode.task!r}; it knows {', '.join(PARAMS)}")
        if action_spec.dim != 7:
            raise VlaBenchError(f"simpler-expert drives the 7-d WidowX action, got an action spec of {action_spec.dim}")
        self.p = PARAMS[episode.task]
        self.phase, self.phase_steps, self.goal, self.yaw_goal = "approach", 0, None, None

    # -- geometry ---------------------------------------------------------------------------------------
    @staticmethod
    def _long_axis_yaw(pose: np.ndarray, size: np.ndarray) -> tuple[float, float]:
        """World yaw of the object's longest horizontal axis and the symmetry period of a grasp about it."""
        r = _rot(pose[3:])
        axes = [r[:, i] for i in range(3)]
        horiz = [np.linalg.norm(a[:2]) * s for a, s in zip(axes, size)]  # extent each axis spans in xy
        i = int(np.argmax(horiz))
        others = sorted(horiz)[-2]
        period = np.pi / 2 if others > 0.8 * horiz[i] else np.pi  # near-square footprint (cubes): 90 deg symmetry
        return float(np.arctan2(axes[i][1], axes[i][0])), period

    def _plan(self, pv: dict) -> None:
        src, tgt = pv["source_pose"], pv["target_pose"]
        ph, p = self.phase, self.p
        grasp = src[:3] + np.array([0, 0, p.grasp_dz])
        if ph == "approach":
            yaw, period = self._long_axis_yaw(src, pv["source_size"])
            # fingers close along the gripper's y axis: put it across the long axis
            self.yaw_goal = (yaw + np.pi / 2, period)
            self.goal = grasp + np.array([0, 0, p.hover])
        elif ph == "descend":
            self.goal = grasp
        elif ph == "lift":
            self.goal = np.array([*pv["tcp_pose"][:2], self.table_z + p.lift])
        elif ph == "carry":
            self.goal = np.array([*tgt[:2], self.table_z + p.lift])
        elif ph == "lower":
            top = tgt[2] + abs(pv["target_bbox"][2]) / 2
            drop = top + abs(pv["source_bbox"][2]) / 2 + p.place_dz
            self.goal = np.array([*tgt[:2], drop + (pv["tcp_pose"][2] - src[2])])
        elif ph == "retreat":
            self.goal = pv["tcp_pose"][:3] + np.array([0, 0, 0.05])

    # -- control ----------------------------------------------------------------------------------------
    def act(self, obs: Observation) -> np.ndarray:
        pv = obs.privileged
        if pv is None:
            raise VlaBenchError("simpler-expert needs obs.privileged (build the env with EnvConfig(privileged=True))")
        if obs.step == 0 or not hasattr(self, "table_z"):
            self.table_z = pv["source_pose"][2]
        if self.goal is None:
            self._plan(pv)
        base_r = _rot(pv["base_pose"][3:])
        ee_w, target_b = pv["tcp_pose"], pv["target_tcp_pose_base"]
        goal_b = base_r.T @ (self.goal - pv["base_pose"][:3])
        delta = goal_b - target_b[:3]
        n = np.linalg.norm(delta)
        # held objects (a thin spoon above all) slip under fast lifts and swings: go slower while carrying
        cap = {"lift": 0.5, "carry": 0.67}.get(self.phase, 1.0) * self.max_step
        if self.phase in ("lift", "carry"):  # and ramp up the speed from rest
            cap = min(cap, 0.006 * (self.phase_steps + 1))
        if n > cap:
            delta *= cap / n
        dyaw = 0.0
        yaw_err = 0.0
        if self.yaw_goal is not None and self.phase in ("approach", "descend"):
            close_axis = _rot(ee_w[3:])[:, 1]
            yaw_err = _wrap(self.yaw_goal[0] - np.arctan2(close_axis[1], close_axis[0]), self.yaw_goal[1])
            dyaw = float(np.clip(yaw_err, -self.max_yaw_step, self.max_yaw_step))
        grip = CLOSE if self.phase in ("close", "lift", "carry", "lower") else OPEN
        self.phase_steps += 1
        reached = np.linalg.norm(self.goal - ee_w[:3]) < self.tolerance and abs(yaw_err) < 0.08
        self._advance(reached)
        return np.array([*delta, 0.0, 0.0, dyaw, grip])

    def _advance(self, reached: bool) -> None:
        order = ["approach", "descend", "close", "lift", "carry", "lower", "release", "retreat", "hold"]
        timed = {"close": 5, "release": 3}
        limit = {"approach": 12, "descend": 8, "lift": 8, "carry": 14, "lower": 8, "retreat": 5}
        ph = self.phase
        if ph == "hold":
            return
        done = (self.phase_steps >= timed[ph]) if ph in timed else (reached or self.phase_steps >= limit[ph])
        if done:
            self.phase = order[order.index(ph) + 1]
            self.phase_steps = 0
            if self.phase not in ("close", "release", "hold"):
                self.goal = None  # re-plan from the new state on the next call
