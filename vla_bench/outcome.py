"""Why an episode failed: per-episode failure outcomes in categories its suite declares, and the breakdown
tables, plots and comparisons built from them.

A suite's env writes ``metrics["outcome"]`` (a category key of its layout's ``outcomes``, from privileged
simulator state) and ``metrics["arm_motion"]`` (``"moving"`` or ``"stalled"`` over the last steps, from
:class:`MotionWatch`). Nothing here names a suite: the categories, their titles and the grouping come from
``ReportLayout.outcomes`` and the ``outcomes`` table's ``group``. A successful episode's outcome is
``success`` whatever it records, an errored one's ``error``; a failed one without a recorded outcome (an older
run) is ``unknown``.
"""
from __future__ import annotations

from collections import Counter, defaultdict, deque
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

OUTCOME = "outcome"
MOTION = "arm_motion"
SUCCESS, ERROR, UNKNOWN = "success", "error", "unknown"
STALLED, MOVING = "stalled", "moving"


@dataclass(frozen=True)
class Outcome:
    """One failure category a suite declares: ``key`` (what ``metrics["outcome"]`` holds), ``title``
    (column header), ``description`` (printed under the table)."""

    key: str
    title: str
    description: str = ""


class MotionWatch:
    """Whether the arm was still moving over the last ``window`` steps: ``stalled`` when every end-effector
    position in the window is within ``tolerance`` (m) of the last one and the gripper reading changed by less
    than ``grip_tolerance``; else ``moving``."""

    def __init__(self, window: int = 30, tolerance: float = 0.005, grip_tolerance: float = 0.002):
        self.window, self.tolerance, self.grip_tolerance = window, tolerance, grip_tolerance
        self.reset()

    def reset(self) -> None:
        self.pos: deque = deque(maxlen=self.window)
        self.grip: deque = deque(maxlen=self.window)

    def add(self, position, gripper: float | None = None) -> None:
        self.pos.append(np.asarray(position, dtype=np.float64)[:3].copy())
        self.grip.append(float(gripper) if gripper is not None else 0.0)

    def metrics(self) -> dict[str, Any]:
        if not self.pos:
            return {}
        p = np.stack(self.pos)
        travel = float(np.linalg.norm(p - p[-1], axis=1).max())
        grip = float(np.ptp(np.asarray(self.grip)))
        stalled = travel < self.tolerance and grip < self.grip_tolerance
        return {MOTION: STALLED if stalled else MOVING, "arm_travel_last_steps": round(travel, 4),
                "arm_motion_window": len(self.pos)}


def outcome_of(result) -> str:
    if result.error is not None:
        return ERROR
    if result.success:
        return SUCCESS
    return str(result.metrics.get(OUTCOME) or UNKNOWN)


def categories(layout) -> list[str]:
    """Every outcome key in report order: success, the suite's categories, then error and unknown."""
    return [SUCCESS, *(o.key for o in layout.outcomes), ERROR, UNKNOWN]


def titles(layout) -> dict[str, str]:
    return {SUCCESS: "Success", ERROR: "Error", UNKNOWN: "Unknown", **{o.key: o.title for o in layout.outcomes}}


def group_of(result, group: str | None) -> str:
    """The row an episode belongs to: its task, or the value of a metric (e.g. CALVIN's failed subtask)."""
    if group is None:
        return result.task
    v = result.metrics.get(group)
    return "(none: success)" if v is None and result.success else str(v if v is not None else "?")


def breakdown_rows(results: list, layout, group: str | None) -> list[tuple[str, list, Counter]]:
    """[(group, results, Counter of outcomes)], the whole cell first as "all"."""
    groups: dict[str, list] = defaultdict(list)
    for r in results:
        groups[group_of(r, group)].append(r)
    out = [("all", results, Counter(outcome_of(r) for r in results))]
    for g in sorted(groups):
        out.append((g, groups[g], Counter(outcome_of(r) for r in groups[g])))
    return out


def outcome_table(spec, layout, cells) -> Any:
    """The report's failure breakdown: per (method, split) and group, episodes per outcome category."""
    import pandas as pd

    from vla_bench.report import Table

    cats = categories(layout)
    names = titles(layout)
    seen = Counter(outcome_of(r) for rs in cells.values() for r in rs)
    shown = [c for c in cats if c not in (ERROR, UNKNOWN) or seen[c]]
    head = spec.group_title or ("Task" if spec.group is None else spec.group)
    rows, data = [], []
    for (label, split), results in cells.items():
        for g, rs, counts in breakdown_rows(results, layout, spec.group):
            n = len(rs)
            base = {"Method": label, spec.split_column or "Split": layout.split_titles.get(split, split), head: g}
            row = {**base, "N": n}
            drow = {**base, "split": split, "N": {"value": n}}
            for c in shown:
                k = counts.get(c, 0)
                row[names[c]] = f"{k} ({100 * k / n:.0f}%)" if n else "–"
                drow[names[c]] = {"value": k / n if n else None, "n": n, "count": k, "outcome": c}
            fails = [r for r in rs if outcome_of(r) not in (SUCCESS, ERROR)]
            stalled = sum(r.metrics.get(MOTION) == STALLED for r in fails)
            row["Arm stalled (of failures)"] = f"{stalled}/{len(fails)}" if fails else "–"
            drow["Arm stalled (of failures)"] = {"value": stalled / len(fails) if fails else None,
                                                 "n": len(fails), "count": stalled}
            rows.append(row)
            data.append(drow)
    notes = [f"{names[c]}: {o.description}" for c, o in ((o.key, o) for o in layout.outcomes) if o.description]
    notes.append("Cells: episodes (share of the row's N). Arm stalled: failed episodes whose end effector moved "
                 "less than 5 mm (gripper unchanged) over their last steps; the rest were still moving.")
    return Table(spec.name, pd.DataFrame(rows), notes + list(spec.notes), spec.title, data)


def transitions(pairs: Iterable[tuple[Any, Any]], layout) -> dict[str, Any]:
    """Where B's outcomes went relative to A's over paired episodes: counts[a_outcome][b_outcome]."""
    cats = categories(layout)
    m: dict[str, Counter] = defaultdict(Counter)
    for a, b in pairs:
        m[outcome_of(a)][outcome_of(b)] += 1
    used = [c for c in cats if c in m or any(c in row for row in m.values())]
    return {"categories": used, "titles": {c: titles(layout).get(c, c) for c in used},
            "counts": {a: {b: m[a][b] for b in used} for a in used if a in m}}


__all__ = ["Outcome", "MotionWatch", "outcome_of", "categories", "titles", "outcome_table", "transitions",
           "breakdown_rows", "OUTCOME", "MOTION", "SUCCESS", "ERROR", "UNKNOWN", "STALLED", "MOVING"]
