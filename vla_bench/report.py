"""Result tables in the layouts of the UD-VLA paper (CALVIN, LIBERO, SimplerEnv), with Wilson intervals,
the published reference rows, and every protocol deviation printed under the table it affects."""
from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from vla_bench.metrics import Rate, chain_metrics, flag_rate, per_task, success_rate
from vla_bench.store import load_run
from vla_bench.types import EpisodeResult, VlaBenchError

REFERENCE_DIR = Path(__file__).resolve().parent.parent / "results" / "reference"
CALVIN_SPLITS = {"ABCD_D": "ABCD→D", "ABC_D": "ABC→D", "D_D": "D→D"}
LIBERO_COLUMNS = {"libero_spatial": "Spatial", "libero_object": "Object", "libero_goal": "Goal",
                  "libero_10": "Long", "libero_90": "LIBERO-90"}
SIMPLER_COLUMNS = {"PutSpoonOnTableClothInScene-v1": "Put Spoon", "PutCarrotOnPlateInScene-v1": "Put Carrot",
                   "StackGreenCubeOnYellowCubeBakedTexInScene-v1": "Stack Block",
                   "PutEggplantInBasketScene-v1": "Put Eggplant"}
SIMPLER_REF = {"spoon": "Put Spoon", "carrot": "Put Carrot", "block": "Stack Block", "eggplant": "Put Eggplant",
               "overall": "Overall"}


@dataclass
class Run:
    path: Path
    manifest: dict[str, Any]
    results: list[EpisodeResult]

    @property
    def suite(self) -> str:
        return self.manifest["suite"]

    @property
    def label(self) -> str:
        return self.manifest.get("label") or self.manifest["policy"]


@dataclass
class Table:
    name: str
    frame: pd.DataFrame
    notes: list[str] = field(default_factory=list)


def load_runs(paths: list[str | Path]) -> list[Run]:
    runs = []
    for p in paths:
        manifest, results = load_run(Path(p))
        runs.append(Run(Path(p), manifest, results))
    return runs


def _merge(runs: list[Run], key) -> dict[Any, list[EpisodeResult]]:
    """Group runs by table cell; runs sharing a cell (cluster shards) must share the protocol fingerprint."""
    cells: dict[Any, list[Run]] = defaultdict(list)
    for r in runs:
        cells[key(r)].append(r)
    out = {}
    for k, rs in cells.items():
        fps = {r.manifest.get("protocol_fingerprint") for r in rs}
        if len(fps) > 1:
            detail = ", ".join(f"{r.path} ({r.manifest.get('protocol_fingerprint')}, deviations: "
                               f"{r.manifest.get('deviations') or 'none'})" for r in rs)
            raise VlaBenchError(
                f"refusing to merge runs with different protocols into one cell {k}: {detail}. "
                "Report them separately or give them different labels."
            )
        merged: dict[str, EpisodeResult] = {}
        for r in rs:
            for e in r.results:
                merged[e.episode_id] = e
        out[k] = sorted(merged.values(), key=lambda e: e.index)
    return out


def _cell(rate: Rate | None, pct: bool, ci: bool, digits: int = 3) -> str:
    return "–" if rate is None or not rate.n else rate.fmt(pct=pct, digits=digits, ci=ci)


def _deviation_notes(runs: list[Run]) -> list[str]:
    notes = []
    for r in runs:
        devs = r.manifest.get("deviations") or []
        if devs:
            notes.append(f"{r.label} ({r.path.name}): deviations from the official protocol: " + "; ".join(devs))
        errors = sum(e.error is not None for e in r.results)
        if errors:
            notes.append(f"{r.label} ({r.path.name}): {errors} episode(s) ended in an error and count as failures")
        req = r.manifest.get("episodes_requested")
        if req is not None and len(r.results) < req:
            notes.append(f"{r.label} ({r.path.name}): incomplete, {len(r.results)} of {req} episodes finished")
    return notes


def _reference(name: str) -> pd.DataFrame | None:
    path = REFERENCE_DIR / f"{name}.csv"
    return pd.read_csv(path) if path.exists() else None


def calvin_tables(runs: list[Run], reference: bool, ci: bool) -> list[Table]:
    cells = _merge(runs, lambda r: (r.label, r.manifest["split"]))
    rows, sub_rows = [], []
    for (label, split), results in cells.items():
        m = chain_metrics(results)
        row = {"Method": label, "Task": CALVIN_SPLITS.get(split, split)}
        for i, rate in enumerate(m.in_a_row, 1):
            row[str(i)] = _cell(rate, False, ci)
        row["Avg. Len."] = f"{m.avg_len:.2f}" + (f" [{m.avg_len_ci[0]:.2f}, {m.avg_len_ci[1]:.2f}]" if ci else "")
        row["N"] = m.n
        rows.append(row)
        for name, rate in sorted(m.per_subtask.items()):
            sub_rows.append({"Method": label, "Task": CALVIN_SPLITS.get(split, split), "Subtask": name,
                             "Success": _cell(rate, True, ci), "Successes": rate.k, "Attempts": rate.n})
    if reference:
        ref = _reference("calvin")
        if ref is not None:
            for _, r in ref.iterrows():
                row = {"Method": f"{r['method']} (paper)", "Task": CALVIN_SPLITS.get(r["split"], r["split"])}
                for i in range(1, 6):
                    row[str(i)] = f"{r[f'task{i}']:.3f}" if pd.notna(r[f"task{i}"]) else "–"
                row["Avg. Len."] = f"{r['avg_len']:.2f}" if pd.notna(r["avg_len"]) else "–"
                row["N"] = ""
                rows.append(row)
    notes = _deviation_notes(runs)
    return [Table("calvin", pd.DataFrame(rows), notes + ["Cells: rate [Wilson 95% CI]; Avg. Len. [normal 95% CI]."
                                                         if ci else ""]),
            Table("calvin_per_subtask", pd.DataFrame(sub_rows))]


def libero_tables(runs: list[Run], reference: bool, ci: bool) -> list[Table]:
    cells = _merge(runs, lambda r: (r.label, r.manifest["split"]))
    by_label: dict[str, dict[str, list[EpisodeResult]]] = defaultdict(dict)
    for (label, split), results in cells.items():
        by_label[label][split] = results
    rows, task_rows = [], []
    for label, splits in by_label.items():
        row = {"Method": label}
        rates = []
        for split, col in LIBERO_COLUMNS.items():
            if split in splits:
                rate = success_rate(splits[split])
                row[col] = _cell(rate, True, ci)
                if split != "libero_90":
                    rates.append(rate)
                for task, trate in per_task(splits[split]).items():
                    task_rows.append({"Method": label, "Suite": col, "Task": task,
                                      "Success": _cell(trate, True, ci), "N": trate.n})
            elif split != "libero_90":
                row[col] = "–"
        if len(rates) == 4:
            row["Average"] = f"{100 * sum(r.value for r in rates) / 4:.1f}%"
        else:
            row["Average"] = "–"
        rows.append(row)
    if reference:
        ref = _reference("libero")
        if ref is not None:
            for _, r in ref.iterrows():
                rows.append({"Method": f"{r['method']} (paper)",
                             **{c: (f"{100 * r[k]:.1f}%" if pd.notna(r[k]) else "–")
                                for k, c in (("spatial", "Spatial"), ("object", "Object"), ("goal", "Goal"),
                                             ("long", "Long"), ("average", "Average"))}})
    frame = pd.DataFrame(rows)
    cols = ["Method"] + [c for c in ("Spatial", "Object", "Goal", "Long", "Average", "LIBERO-90") if c in frame]
    notes = _deviation_notes(runs) + (["Cells: success rate [Wilson 95% CI]; Average = mean of the four suites."]
                                      if ci else [])
    return [Table("libero", frame[cols], notes), Table("libero_per_task", pd.DataFrame(task_rows))]


def simpler_tables(runs: list[Run], reference: bool, ci: bool) -> list[Table]:
    cells = _merge(runs, lambda r: (r.label, r.manifest["split"]))
    rows, grasp_rows = [], []
    for (label, split), results in cells.items():
        row, grow = {"Method": label}, {"Method": label}
        tasks = per_task(results)
        vals = []
        for task, col in SIMPLER_COLUMNS.items():
            rate = tasks.get(task)
            row[col] = _cell(rate, True, ci)
            if rate is not None and rate.n:
                vals.append(rate.value)
            g = flag_rate([e for e in results if e.task == task], "grasped")
            grow[col] = _cell(g, True, ci)
        row["Overall"] = f"{100 * sum(vals) / len(vals):.1f}%" if len(vals) == 4 else "–"
        g_all = flag_rate(results, "grasped")
        grow["Overall"] = _cell(g_all, True, False)
        rows.append(row)
        grasp_rows.append(grow)
    if reference:
        ref = _reference("simpler")
        if ref is not None:
            for _, r in ref.iterrows():
                rows.append({"Method": f"{r['method']} (paper)",
                             **{c: (f"{100 * r[k]:.1f}%" if k in r and pd.notna(r[k]) else "–")
                                for k, c in SIMPLER_REF.items()}})
    notes = _deviation_notes(runs)
    if any(any("stand-in" in d for d in (r.manifest.get("deviations") or [])) for r in runs):
        notes.insert(0, "SimplerEnv numbers above were produced with stand-in asset files (see assets README): "
                        "they are not official SimplerEnv numbers.")
    return [Table("simpler", pd.DataFrame(rows), notes + ["Overall = mean of the four tasks."]),
            Table("simpler_grasp", pd.DataFrame(grasp_rows), ["Grasp rate: the gripper held the source object "
                                                              "at some step of the episode."])]


def generic_tables(suite: str, runs: list[Run], ci: bool) -> list[Table]:
    cells = _merge(runs, lambda r: (r.label, r.manifest["split"]))
    rows = []
    for (label, split), results in cells.items():
        rate = success_rate(results)
        rows.append({"Method": label, "Split": split, "Success": _cell(rate, True, ci), "N": rate.n,
                     "Errors": sum(e.error is not None for e in results)})
    return [Table(suite, pd.DataFrame(rows), _deviation_notes(runs))]


def build_tables(runs: list[Run], reference: bool = False, ci: bool = True) -> list[Table]:
    if not runs:
        raise VlaBenchError("no run directories given")
    by_suite: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        by_suite[r.suite].append(r)
    tables: list[Table] = []
    for suite, rs in by_suite.items():
        if suite == "calvin":
            tables += calvin_tables(rs, reference, ci)
        elif suite == "libero":
            tables += libero_tables(rs, reference, ci)
        elif suite == "simpler":
            tables += simpler_tables(rs, reference, ci)
        else:
            tables += generic_tables(suite, rs, ci)
    return tables


TITLES = {"calvin": "CALVIN: tasks completed in a row", "calvin_per_subtask": "CALVIN: success per subtask",
          "libero": "LIBERO: success rate per suite", "libero_per_task": "LIBERO: success per task",
          "simpler": "SimplerEnv-WidowX: success rate", "simpler_grasp": "SimplerEnv-WidowX: grasp rate"}


def to_markdown(tables: list[Table]) -> str:
    parts = []
    for t in tables:
        if t.frame.empty:
            continue
        parts.append(f"### {TITLES.get(t.name, t.name)}\n\n{t.frame.to_markdown(index=False)}\n")
        notes = [n for n in t.notes if n]
        if notes:
            parts.append("\n".join(f"- {n}" for n in notes) + "\n")
    return "\n".join(parts)


def to_json(tables: list[Table]) -> str:
    return json.dumps({t.name: {"rows": t.frame.to_dict(orient="records"), "notes": [n for n in t.notes if n]}
                       for t in tables}, indent=2, default=str)


def write_report(tables: list[Table], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "report.md", out_dir / "report.json"]
    paths[0].write_text(to_markdown(tables))
    paths[1].write_text(to_json(tables))
    for t in tables:
        p = out_dir / f"{t.name}.csv"
        t.frame.to_csv(p, index=False)
        paths.append(p)
    return paths
