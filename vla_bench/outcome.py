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


def outcome_rows(spec, layout, cells) -> tuple[list[dict], list[dict], list[str]]:
    """The report's failure breakdown: per (method, split) and group, episodes per outcome category, as
    (formatted rows, the same rows as numbers, notes); ``report`` makes the table of them."""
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
    return rows, data, notes + list(spec.notes)


def transitions(pairs: Iterable[tuple[Any, Any]], layout) -> dict[str, Any]:
    """Where B's outcomes went relative to A's over paired episodes: counts[a_outcome][b_outcome]."""
    cats = categories(layout)
    m: dict[str, Counter] = defaultdict(Counter)
    for a, b in pairs:
        m[outcome_of(a)][outcome_of(b)] += 1
    used = [c for c in cats if c in m or any(c in row for row in m.values())]
    return {"categories": used, "titles": {c: titles(layout).get(c, c) for c in used},
            "counts": {a: {b: m[a][b] for b in used} for a in used if a in m}}


PALETTE = ("#ef6c00", "#6d4c41", "#1565c0", "#ad1457", "#00838f", "#9e9d24", "#5e35b1", "#d84315")
FIXED = {SUCCESS: "#2e7d32", ERROR: "#8e24aa", UNKNOWN: "#bdbdbd"}


def colours(layout) -> dict[str, str]:
    return {**{o.key: PALETTE[i % len(PALETTE)] for i, o in enumerate(layout.outcomes)}, **FIXED}


def outcomes_html(layout, runs: list, tables: list, out_dir, video_file, k: int = 3) -> str:
    """The HTML report's failure breakdown: per outcomes table, a stacked bar per row (task or group) and, per
    run and category, links to up to ``k`` episodes' videos (paths relative to the page)."""
    import html
    import os
    from pathlib import Path

    esc = lambda x: html.escape("" if x is None else str(x), quote=True)  # noqa: E731
    cats, names, col = categories(layout), titles(layout), colours(layout)
    parts = []
    for spec, table in zip(layout.tables, tables):
        if spec.kind != "outcomes" or not table.data:
            continue
        head = spec.group_title or ("Task" if spec.group is None else spec.group)
        used = [c for c in cats if any((d.get(names[c]) or {}).get("count") for d in table.data)]
        legend = "".join(f'<span class="okey"><i style="background:{col[c]}"></i>{esc(names[c])}</span>' for c in used)
        rows = []
        for d in table.data:
            n = (d.get("N") or {}).get("value") or 0
            segs = []
            for c in used:
                cnt = (d.get(names[c]) or {}).get("count") or 0
                if cnt and n:
                    segs.append(f'<span style="width:{100 * cnt / n:.3f}%;background:{col[c]}" '
                                f'title="{esc(names[c])}: {cnt} of {n}"></span>')
            label = f"{d.get('Method')} · {d.get(spec.split_column or 'Split')} · {d.get(head)}"
            rows.append(f'<div class="orow"><div class="olabel" title="{esc(label)}">{esc(label)}</div>'
                        f'<div class="obar">{"".join(segs)}</div><div class="on">{n}</div></div>')
        links = []
        for run in runs:
            by_cat: dict[str, list] = defaultdict(list)
            for e in sorted(run.results, key=lambda r: r.index):
                c = outcome_of(e)
                if c == SUCCESS:
                    continue
                path = video_file(run, e)
                if path is not None and len(by_cat[c]) < k:
                    by_cat[c].append((e, os.path.relpath(Path(path).resolve(), Path(out_dir).resolve())))
            for c in used:
                if by_cat.get(c):
                    items = ", ".join(f'<a class="outcome-link" href="{esc("/".join(Path(rel).parts))}">'
                                      f"{esc(e.episode_id)}</a>" for e, rel in by_cat[c])
                    links.append(f'<li><i style="background:{col[c]}"></i>{esc(run.label)} ({esc(run.path.name)}), '
                                 f"{esc(names[c])}: {items}</li>")
        video = (f'<p class="small">Videos of up to {k} episodes per outcome (linked):</p><ul class="olinks">'
                 f'{"".join(links)}</ul>') if links else ""
        parts.append(f'<div class="outcomes" id="outcomes-{esc(spec.name)}"><h3>Why episodes failed: '
                     f"{esc(spec.title)}</h3><div class=\"olegend\">{legend}</div>{''.join(rows)}{video}</div>")
    return "".join(parts)


OUTCOME_CSS = (".outcomes .orow{display:flex;align-items:center;gap:8px;margin:2px 0}"
               ".outcomes .olabel{width:380px;overflow:hidden;text-overflow:ellipsis;white-space:nowrap;font-size:12px}"
               ".outcomes .obar{flex:0 0 480px;height:14px;display:flex;background:#eee;border:1px solid #ccc}"
               ".outcomes .obar span{display:block;height:100%}.outcomes .on{font-size:12px;color:#666}"
               ".outcomes i{display:inline-block;width:10px;height:10px;margin:0 4px 0 10px}"
               ".outcomes .olinks{list-style:none;padding-left:0;font-size:12px}")


__all__ = ["outcomes_html", "OUTCOME_CSS", "Outcome", "MotionWatch", "outcome_of", "categories", "titles", "outcome_rows", "transitions",
           "breakdown_rows", "OUTCOME", "MOTION", "SUCCESS", "ERROR", "UNKNOWN", "STALLED", "MOVING"]
