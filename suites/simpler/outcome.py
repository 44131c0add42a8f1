"""SimplerEnv failure outcomes, from ManiSkill's per-step flags (``is_src_obj_grasped``,
``consecutive_grasp``, ``src_on_target``, ``success``), tracked over the episode, and the arm's motion."""
from __future__ import annotations

from typing import Any

import numpy as np

from vla_bench.outcome import MotionWatch, Outcome

WINDOW = 5  # arm motion over the last second (5 Hz)

OUTCOMES = (
    Outcome("not_grasped", "Never grasped", "ManiSkill never saw both fingers on the source object"),
    Outcome("grasp_not_held", "Grasp not held", "grasped at some step, but never for ManiSkill's consecutive-grasp "
                                                "window (a touch or a slip)"),
    Outcome("not_on_target", "Held, not on target", "held the source (consecutive grasp) but it never got onto "
                                                    "the target"),
    Outcome("on_target_not_released", "On target, not released", "the source is on the target at the final step "
                                                                 "but still grasped (success needs it released)"),
    Outcome("on_target_lost", "On target earlier, lost", "the source was on the target at some step, not at the "
                                                         "final step (the official success is the final step's)"),
)


class FlagOutcome:
    def __init__(self):
        self.motion = MotionWatch(WINDOW, tolerance=0.005, grip_tolerance=0.02)

    def reset(self, flags: dict[str, Any], obs) -> None:
        self.ever = {k: False for k in ("is_src_obj_grasped", "consecutive_grasp", "src_on_target", "success")}
        self.motion.reset()
        self.step(flags, obs)

    def step(self, flags: dict[str, Any], obs) -> None:
        for k in self.ever:
            self.ever[k] |= bool(flags.get(k, False))
        self.motion.add(np.asarray(obs.state["ee_pose_world"])[:3], float(obs.proprio[-1]))

    def metrics(self, final: dict[str, Any], success: bool) -> dict[str, Any]:
        out = {**self.motion.metrics(), "ever_grasped": self.ever["is_src_obj_grasped"],
               "ever_consecutive_grasp": self.ever["consecutive_grasp"],
               "ever_on_target": self.ever["src_on_target"] or self.ever["success"]}
        if success:
            return out
        if final.get("src_on_target"):
            kind = "on_target_not_released"
        elif out["ever_on_target"]:
            kind = "on_target_lost"
        elif out["ever_consecutive_grasp"]:
            kind = "not_on_target"
        elif out["ever_grasped"] or final.get("is_src_obj_grasped"):
            kind = "grasp_not_held"
        else:
            kind = "not_grasped"
        return {**out, "outcome": kind}
