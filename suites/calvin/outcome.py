"""CALVIN failure outcomes, from the task oracle: for the subtask that ended a chain, did another of the 34
tasks happen instead (a wrong-task completion) or nothing at all; and was the arm still moving at the end.

During each subtask the oracle lists every task achieved between the subtask's start info and the current info
(``oracle.achieved_tasks``, upstream's ``get_task_info_for_set``) every ``EVERY`` steps and at the subtask's end;
the first other task seen is the wrong one.
"""
from __future__ import annotations

from typing import Any

from vla_bench.outcome import MotionWatch, Outcome
from vla_bench.suites.calvin import oracle

EVERY = 6  # oracle checks of all 34 tasks every 6 steps (5 Hz) cost ~4 ms each; the subtask's own runs every step
WINDOW = 30  # arm motion over the last second (30 Hz)

WRONG, NOTHING_STALLED, NOTHING_MOVING = "wrong_subtask", "nothing_stalled", "nothing_moving"
OUTCOMES = (
    Outcome(WRONG, "Wrong subtask", "another CALVIN task was achieved during the failed subtask (the oracle, "
                                    "start of that subtask vs. any later check)"),
    Outcome(NOTHING_STALLED, "Nothing happened, arm stalled",
            "no task achieved during the failed subtask and the arm stood still over its last second"),
    Outcome(NOTHING_MOVING, "Nothing happened, arm moving",
            "no task achieved during the failed subtask; the arm was still moving when its 360 steps ran out"),
)


class ChainOutcome:
    def __init__(self, tasks: dict):
        self.tasks = tasks
        self.motion = MotionWatch(WINDOW)

    def reset(self, robot_obs) -> None:
        self.motion.reset()
        self.wrong: list[str] = []
        self.n = 0
        self.motion.add(robot_obs[:3], robot_obs[6])

    def subtask_started(self) -> None:
        self.wrong, self.n = [], 0

    def step(self, subtask: str, start_info: dict, info: dict, robot_obs, ended: bool) -> None:
        self.motion.add(robot_obs[:3], robot_obs[6])
        self.n += 1
        if ended or self.n % EVERY == 0:
            for t in sorted(oracle.achieved_tasks(start_info, info, tasks=self.tasks) - {subtask}):
                if t not in self.wrong:
                    self.wrong.append(t)

    def metrics(self, failed_subtask: str | None) -> dict[str, Any]:
        m = self.motion.metrics()
        if failed_subtask is None:
            return m
        if self.wrong:
            out = WRONG
        else:
            out = NOTHING_STALLED if m.get("arm_motion") == "stalled" else NOTHING_MOVING
        return {**m, "outcome": out, "wrong_tasks": list(self.wrong)}
