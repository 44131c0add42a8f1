"""LIBERO failure outcomes, from the BDDL goal and the simulator: which goal predicates held at the end, and
for the object the first unmet predicate moves, the furthest stage it reached during the episode:

``reached`` (the gripper came within 3 cm of the object's collision box), ``grasped`` (robosuite's
``_check_grasp``: both fingers in contact), ``lifted`` (grasped and raised 3 cm above where it started) and
``at_target`` (its predicate held at some step, e.g. it was in the basket, and no longer holds at the end). For
fixture predicates (Open/Close/TurnOn/TurnOff) the stages are reached and at_target.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vla_bench.outcome import MotionWatch, Outcome

REACH = 0.03
LIFT = 0.03
EVERY = 5  # goal predicates every 5 steps (4 Hz) and at the end
WINDOW = 20  # arm motion over the last second (20 Hz)
STAGES = ("not_reached", "reached", "grasped", "lifted", "at_target")
MOVES = ("on", "in")  # predicates whose first argument is the object the goal moves

OUTCOMES = (
    Outcome("not_reached", "Object not reached", "the gripper never came within 3 cm of the object the first "
                                                 "unmet goal predicate is about"),
    Outcome("reached", "Reached, not grasped", "the gripper reached that object but never grasped it (or, for a "
                                               "drawer, stove or door, never made its predicate hold)"),
    Outcome("grasped", "Grasped, not lifted", "the object was grasped but never raised 3 cm"),
    Outcome("lifted", "Lifted, not placed", "the object was lifted but never reached its target region"),
    Outcome("at_target", "At target, undone", "the predicate held at some step but not at the end (e.g. the "
                                              "object fell back out, or another predicate failed)"),
)


class GoalOutcome:
    def __init__(self):
        self.motion = MotionWatch(WINDOW)

    def reset(self, env, raw: dict[str, Any]) -> None:
        """``env``: LIBERO's inner robosuite env, after the reset's wait steps."""
        self.goal = [[str(x) for x in g] for g in env.parsed_problem["goal_state"]]
        self.stage = [0] * len(self.goal)
        self.z0 = {}
        for g in self.goal:
            obj = g[1]
            if obj in env.obj_body_id:
                self.z0[obj] = float(env.sim.data.body_xpos[env.obj_body_id[obj]][2])
        self.n = 0
        self.motion.reset()
        self._observe(env, raw, True)

    def _observe(self, env, raw: dict[str, Any], check_goal: bool) -> None:
        from vla_bench.suites.libero.privileged import boxes

        eef = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        q = raw.get("robot0_gripper_qpos")
        self.motion.add(eef, float(q[0] - q[1]) if q is not None else None)
        m, d = env.sim.model._model, env.sim.data._data
        for i, g in enumerate(self.goal):
            if self.stage[i] == len(STAGES) - 1:
                continue
            obj = g[1]
            body = env.obj_body_id.get(obj)
            if body is None:
                continue
            moves = g[0].lower() in MOVES and obj in env.objects_dict
            if self.stage[i] < 1 and np.linalg.norm(d.xpos[body] - eef) < 0.4:
                lo, hi = boxes(m, d, body)[0]
                if np.linalg.norm(np.maximum(0, np.maximum(lo - eef, eef - hi))) < REACH:
                    self.stage[i] = 1
            if moves and self.stage[i] >= 1 and self.stage[i] < 3:
                if env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.objects_dict[obj]):
                    self.stage[i] = max(self.stage[i], 2)
                    if float(d.xpos[body][2]) - self.z0.get(obj, np.inf) > LIFT:
                        self.stage[i] = 3
            if check_goal and env._eval_predicate(g):
                self.stage[i] = len(STAGES) - 1

    def step(self, env, raw: dict[str, Any], ended: bool) -> None:
        self.n += 1
        self._observe(env, raw, ended or self.n % EVERY == 0)

    def metrics(self, env, success: bool) -> dict[str, Any]:
        holds = [bool(env._eval_predicate(g)) for g in self.goal]
        out: dict[str, Any] = {**self.motion.metrics(), "goal": [" ".join(g) for g in self.goal],
                               "goal_holds": holds, "goal_stages": [STAGES[s] for s in self.stage]}
        if not success:
            i = next((k for k, h in enumerate(holds) if not h), 0)
            out["outcome"] = STAGES[self.stage[i]] if self.goal else "not_reached"
            out["outcome_object"] = self.goal[i][1] if self.goal else None
        return out
