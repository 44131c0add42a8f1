"""Result tables in the layout each suite declares (``Suite.report``), with Wilson intervals, the published
reference rows, every protocol deviation and warning printed under the table it affects.

Nothing here names a suite: a run's manifest says which suite made it, the suite's class says how its
report looks, and a suite that declares nothing gets ``suite.default_layout``.
"""
from __future__ import annotations

import json
import re
from collections import defaultdict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import pandas as pd

from vla_bench import registry, stopping
from vla_bench.metrics import Rate, chain_metrics, flag_rate, per_task, success_rate
from vla_bench.episode import is_lost
from vla_bench.outcome import outcome_rows
from vla_bench.fileio import output_folder, write_outputs
from vla_bench.store import Manifest, load_run
from vla_bench.suite import Column, ReportLayout, default_layout
from vla_bench.suite import Table as TableLayout
from vla_bench.types import EpisodeResult, VlaBenchError

# Published rows ship as package data (vla_bench/reference/*.csv), so a non-editable install has them.
REFERENCE_DIR = Path(str(resources.files("vla_bench").joinpath("reference")))
EMPTY = "–"
SCHEMA_VERSION = 2  # report.json; docs/report-json.md


@dataclass
class Run:
    path: Path
    manifest: Manifest
    results: list[EpisodeResult]

    @property
    def suite(self) -> str:
        return self.manifest.suite

    @property
    def label(self) -> str:
        return self.manifest.label or self.manifest.policy

    @property
    def warnings(self) -> list[str]:
        return list(self.manifest.warnings or self.manifest.protocol.get("warnings") or [])


@dataclass
class ReportTable:
    """A built table: ``frame`` holds the formatted cells; ``data`` the same rows as numbers
    (``{value, lo, hi, n, k}`` per cell) for JSON."""

    name: str
    frame: pd.DataFrame
    notes: list[str] = field(default_factory=list)
    title: str = ""
    data: list[dict[str, Any]] = field(default_factory=list)


def load_runs(paths: list[str | Path]) -> list[Run]:
    runs = []
    for p in paths:
        manifest, results = load_run(Path(p))
        # a run stopped by --stop-when counts only the episodes of the stopped prefix (vla_bench.stopping)
        runs.append(Run(Path(p), manifest, stopping.counted(manifest, results)))
    return runs


def layout_of(run: Run) -> ReportLayout:
    cls = registry.suite_class(run.manifest.suite_ref or run.suite)
    layout = getattr(cls, "report", None) if cls is not None else None  # an uninstalled suite: generic
    return layout if isinstance(layout, ReportLayout) else default_layout(run.suite)


def merge_cells(runs: list[Run]) -> dict[tuple[str, str], list[EpisodeResult]]:
    """Group runs by (label, split); runs sharing a cell (cluster shards) must share the protocol fingerprint."""
    cells: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        cells[(r.label, r.manifest.split)].append(r)
    out = {}
    for k, rs in cells.items():
        fps = {r.manifest.protocol_fingerprint for r in rs}
        if len(fps) > 1:
            detail = ", ".join(f"{r.path} ({r.manifest.protocol_fingerprint}, deviations: "
                               f"{r.manifest.deviations or 'none'})" for r in rs)
            raise VlaBenchError(
                f"refusing to merge runs with different protocols into one cell {k}: {detail}. "
                "Report them separately or give them different labels."
            )
        merged: dict[str, EpisodeResult] = {}
        for r in rs:
            for e in r.results:
                merged[e.episode_id] = e
        # an episode lost to infrastructure (policy service or Ray node gone) says nothing about the policy
        out[k] = sorted((e for e in merged.values() if not is_lost(e)), key=lambda e: e.index)
    return out


def _rate_cell(rate: Rate | None, pct: bool, ci: bool) -> tuple[str, dict | None]:
    if rate is None or not rate.n:
        return EMPTY, None
    lo, hi = rate.ci
    return rate.fmt(pct=pct, digits=3, ci=ci), {"value": rate.value, "lo": lo, "hi": hi, "n": rate.n,
                                                 "successes": rate.k}


def _value_text(v: float, col: Column) -> str:
    if col.metric == "avg_len":
        return f"{v:.2f}"
    return f"{100 * v:.1f}%" if col.pct else f"{v:.3f}"


def _column_cell(col: Column, results: list[EpisodeResult], done: dict[str, dict | None], ci: bool,
                 chain_length: int) -> tuple[Any, dict | None]:
    rs = [e for e in results if col.task is None or e.task == col.task]
    metric = col.metric
    if metric == "n":
        return len(rs), {"value": len(rs)}
    if metric == "errors":
        n = sum(e.error is not None for e in rs)
        return n, {"value": n}
    if metric == "mean":
        vals = [done.get(t) for t in col.of]
        if not vals or any(v is None for v in vals):
            return EMPTY, None
        mean = sum(v["value"] for v in vals) / len(vals)
        return _value_text(mean, col), {"value": mean, "of": list(col.of)}
    if not rs:
        return EMPTY, None
    if metric == "success":
        return _rate_cell(success_rate(rs), col.pct, ci and col.ci)
    if metric.startswith("flag:"):
        return _rate_cell(flag_rate(rs, metric[5:]), col.pct, ci and col.ci)
    if metric.startswith("chain:"):
        m = chain_metrics(rs, chain_length)
        return _rate_cell(m.in_a_row[int(metric[6:]) - 1], col.pct, ci and col.ci)
    if metric == "avg_len":
        m = chain_metrics(rs, chain_length)
        lo, hi = m.avg_len_ci
        text = f"{m.avg_len:.2f}" + (f" [{lo:.2f}, {hi:.2f}]" if ci and col.ci else "")
        return text, {"value": m.avg_len, "lo": lo, "hi": hi, "n": m.n}
    raise VlaBenchError(f"report layout: unknown metric {metric!r} in column {col.title!r}")


def reference_frame(layout: ReportLayout) -> pd.DataFrame | None:
    if not layout.reference_csv:
        return None
    path = reference_path(layout.reference_csv)
    return pd.read_csv(path) if path.exists() else None


def reference_path(name: str) -> Path:
    """A reference CSV: an absolute path as given, else the file of that name in the package data."""
    path = Path(name)
    return path if path.is_absolute() else REFERENCE_DIR / path


def _summary(spec: TableLayout, layout: ReportLayout, cells, reference: bool, ci: bool) -> ReportTable:
    titles = layout.split_titles
    rows: list[dict[str, Any]] = []
    data: list[dict[str, Any]] = []
    groups: dict[tuple, list[tuple[str, list[EpisodeResult]]]] = defaultdict(list)
    for (label, split), results in cells.items():
        groups[(label, split) if spec.split_column else (label,)].append((split, results))
    for key, parts in groups.items():
        row: dict[str, Any] = {"Method": key[0]}
        drow: dict[str, Any] = {"Method": key[0]}
        if spec.split_column:
            row[spec.split_column] = titles.get(key[1], key[1])
            drow["split"] = key[1]
        done: dict[str, dict | None] = {}
        for col in spec.columns:
            results = [e for split, rs in parts if col.split is None or split == col.split for e in rs]
            text, num = _column_cell(col, results, done, ci, layout.chain_length)
            row[col.title], drow[col.title] = text, num
            done[col.title] = num
        rows.append(row)
        data.append(drow)
    if reference and spec.reference:
        ref = reference_frame(layout)
        for _, r in (ref.iterrows() if ref is not None else ()):
            row = {"Method": f"{r['method']} (paper)"}
            drow = {"Method": r["method"], "published": True}
            if spec.split_column:
                split = str(r[layout.reference_split]) if layout.reference_split else ""
                row[spec.split_column] = titles.get(split, split)
                drow["split"] = split
            for col in spec.columns:
                v = r[col.reference] if col.reference and col.reference in r else None
                ok = v is not None and pd.notna(v)
                row[col.title] = _value_text(float(v), col) if ok else ("" if col.metric == "n" else EMPTY)
                drow[col.title] = {"value": float(v)} if ok else None
            rows.append(row)
            data.append(drow)
    frame = pd.DataFrame(rows)
    for col in spec.columns:  # a split nobody ran and nobody published has no column
        if col.title in frame and col.split and not col.reference and (frame[col.title] == EMPTY).all():
            frame = frame.drop(columns=col.title)
    return ReportTable(spec.name, frame, [], spec.title, data)


def _breakdown(spec: TableLayout, layout: ReportLayout, cells, ci: bool) -> ReportTable:
    titles = layout.split_titles
    rows, data = [], []
    for (label, split), results in cells.items():
        if spec.kind == "per_subtask":
            m = chain_metrics(results, layout.chain_length)
            items = [(name, m.per_subtask[name]) for name in sorted(m.per_subtask)]
            head = "Subtask"
        else:
            items = list(per_task(results).items())
            head = "Task"
        for name, rate in items:
            text, num = _rate_cell(rate, True, ci)
            base = {"Method": label, spec.split_column or "Split": titles.get(split, split), head: name}
            if spec.kind == "per_subtask":
                rows.append({**base, "Success": text, "Successes": rate.k, "Attempts": rate.n})
            else:
                rows.append({**base, "Success": text, "N": rate.n})
            data.append({**base, "split": split, "Success": num})
    return ReportTable(spec.name, pd.DataFrame(rows), [], spec.title, data)


DEVIATION_NOTE = ": deviations from the official protocol: "


def _run_notes(runs: list[Run]) -> list[str]:
    notes = []
    for w in dict.fromkeys(w for r in runs for w in r.warnings):
        notes.append(w)
    for r in runs:
        devs = r.manifest.deviations
        if devs:
            notes.append(f"{r.label} ({r.path.name}){DEVIATION_NOTE}" + "; ".join(devs))
        floor = (r.manifest.policy_built or {}).get("floor")
        if floor:  # a policy class's ``floor``: a baseline that shows what a score needs no learning (or eyes) for
            notes.append(f"{r.label} ({r.path.name}) is a floor: {floor}")
        lost = sum(is_lost(e) for e in r.results)
        errors = sum(e.error is not None for e in r.results) - lost
        if errors:
            notes.append(f"{r.label} ({r.path.name}): {errors} episode(s) ended in an error and count as failures")
        if lost:
            notes.append(f"{r.label} ({r.path.name}): {lost} episode(s) were lost to infrastructure (policy "
                         "service or node gone) and are not counted; rerun with --retry-errors")
        stop = stopping.report_note(r.manifest, r.results, f"{r.label} ({r.path.name})")
        if stop:
            notes.append(stop)
        req = r.manifest.episodes_requested
        if req is not None and len(r.results) < req and not (r.manifest.early_stop or {}).get("stopped"):
            notes.append(f"{r.label} ({r.path.name}): incomplete, {len(r.results)} of {req} episodes finished")
    return notes


def _ci_note(spec: TableLayout) -> str:
    metrics = {c.metric for c in spec.columns if c.ci}
    parts = []
    if any(m == "success" or m.startswith(("chain:", "flag:")) for m in metrics):
        parts.append("rate [Wilson 95% CI]")
    if "avg_len" in metrics:
        parts.append("Avg. Len. [normal 95% CI]")
    return ("Cells: " + "; ".join(parts) + ".") if parts else ""


def suite_tables(layout: ReportLayout, runs: list[Run], reference: bool = False, ci: bool = True) -> list[ReportTable]:
    """The tables of one suite's runs, in the suite's layout."""
    cells = merge_cells(runs)
    out = []
    run_notes = _run_notes(runs)
    for spec in layout.tables:
        if spec.kind == "summary":
            table = _summary(spec, layout, cells, reference, ci)
            table.notes = run_notes + ([_ci_note(spec)] if ci else []) + list(spec.notes)
        elif spec.kind == "outcomes":
            rows, data, notes = outcome_rows(spec, layout, cells)
            table = ReportTable(spec.name, pd.DataFrame(rows), notes, spec.title, data)
            table.notes = [n for n in run_notes if DEVIATION_NOTE in n] + list(table.notes)
        else:
            table = _breakdown(spec, layout, cells, ci)
            table.notes = [n for n in run_notes if DEVIATION_NOTE in n] + list(spec.notes)  # under every table
        out.append(table)
    return out


def build_tables(runs: list[Run], reference: bool = False, ci: bool = True) -> list[ReportTable]:
    if not runs:
        raise VlaBenchError("no run directories given")
    by_suite: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        by_suite[r.suite].append(r)
    tables: list[ReportTable] = []
    for rs in by_suite.values():
        tables += suite_tables(layout_of(rs[0]), rs, reference, ci)
    return tables


def md_text(text: Any) -> Any:
    """Text for markdown that cannot become HTML or break a table: a tag start ``<x``/``</``/``<!``, an entity
    ``&x;`` and ``|`` are escaped (labels, task names and notes come from users and files); other text as is."""
    if not isinstance(text, str):
        return text
    text = _MD_ENTITY.sub("&amp;", text)
    text = _MD_TAG.sub("&lt;", text)
    return text.replace("|", "\\|")


_MD_ENTITY = re.compile(r"&(?=#?\w+;)")
_MD_TAG = re.compile(r"<(?=[A-Za-z/!?])")


def to_markdown(tables: list[ReportTable]) -> str:
    parts = []
    for t in tables:
        if t.frame.empty:
            continue
        frame = t.frame.rename(columns=md_text).apply(lambda col: col.map(md_text))
        parts.append(f"### {md_text(t.title or t.name)}\n\n{frame.to_markdown(index=False)}\n")
        notes = [n for n in t.notes if n]
        if notes:
            parts.append("\n".join(f"- {md_text(n)}" for n in notes) + "\n")
    return "\n".join(parts)


RESERVED_KEYS = ("schema_version", "harness_version", "runs", "tables")
CELL_KEYS = ("text", "value", "lo", "hi", "n", "successes", "interval", "published")


def json_safe(obj: Any) -> Any:
    """JSON-safe: NaN/inf become null (json.dumps would write the invalid token NaN), numpy scalars plain."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and (obj != obj or obj in (float("inf"), float("-inf"))):
        return None
    return obj


def _json_cell(num: dict | None, text: Any, published: bool) -> dict[str, Any]:
    """One metric cell of ``data``: the numbers, the formatted text beside them, which interval ``lo``/``hi``
    are (Wilson 95% for rates, normal 95% for means of counts), and whether it is a published number."""
    num = dict(num or {})
    interval = None
    if num.get("lo") is not None:
        interval = "wilson95" if "successes" in num else "normal95"
    cell = {"text": EMPTY if text is None or (isinstance(text, float) and text != text) else str(text),
            "value": num.pop("value", None), "lo": num.pop("lo", None), "hi": num.pop("hi", None),
            "n": num.pop("n", None), "successes": num.pop("successes", None), "interval": interval,
            "published": published}
    num.pop("published", None)
    cell.update(num)  # e.g. ``of`` for a mean column
    return cell


def _json_table(t: ReportTable, meta: dict[str, Any]) -> dict[str, Any]:
    rows = t.frame.to_dict(orient="records")
    data = []
    for row, drow in zip(rows, t.data):
        published = bool(drow.get("published"))
        out = {}
        for key, val in drow.items():
            if key == "published":
                continue
            if isinstance(val, dict) or (val is None and key not in ("split",)):
                out[key] = _json_cell(val, row.get(key), published)
            else:
                out[key] = val
        out["published"] = published
        data.append(out)
    return {"title": t.title, "suite": meta.get("suite"), "kind": meta.get("kind"),
            "columns": [str(c) for c in t.frame.columns], "rows": rows, "data": data,
            "notes": [n for n in t.notes if n]}


def run_info(run: Run) -> dict[str, Any]:
    """What the JSON report says about one run: identity, protocol fingerprint, deviations, errors."""
    m = run.manifest
    errors = [e.error for e in run.results if e.error is not None]
    reasons: dict[str, int] = defaultdict(int)
    for err in errors:
        reasons[(err.strip().splitlines() or [""])[0][:200]] += 1
    sessions = m.sessions or [{}]
    return {"path": str(run.path), "name": run.path.name, "suite": run.suite, "split": m.split,
            "label": run.label, "policy": m.policy,
            "protocol_fingerprint": m.protocol_fingerprint,
            "protocol_version": m.protocol.get("version"),
            "deviations": list(m.deviations), "warnings": run.warnings,
            "episodes": len(run.results), "episodes_requested": m.episodes_requested,
            "successes": sum(bool(e.success) for e in run.results), "errors": len(errors),
            "error_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "videos": sum(e.video is not None for e in run.results),
            "harness_version": sessions[-1].get("harness_version"), "git_commit": sessions[-1].get("git_commit"),
            "early_stop": stopping.summary(m, run.results)}


def _table_meta(runs: list[Run]) -> dict[str, dict[str, Any]]:
    meta: dict[str, dict[str, Any]] = {}
    for r in runs:
        for spec in layout_of(r).tables:
            meta.setdefault(spec.name, {"suite": r.suite, "kind": spec.kind})
    return meta


def to_json(tables: list[ReportTable], runs: list[Run] | None = None) -> str:
    """The report as data, schema ``SCHEMA_VERSION`` (docs/report-json.md): ``runs`` (fingerprints,
    deviations, error counts), ``tables`` (names in order) and one object per table with ``rows`` (the
    formatted cells) and ``data`` (every metric cell as numbers with its text beside it)."""
    from vla_bench import __version__

    meta = _table_meta(runs or [])
    doc: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "harness_version": __version__,
                           "runs": [run_info(r) for r in runs or []], "tables": [t.name for t in tables]}
    for t in tables:
        if t.name in RESERVED_KEYS:
            raise VlaBenchError(f"report table name {t.name!r} is reserved in report.json; rename the table")
        doc[t.name] = _json_table(t, meta.get(t.name, {}))
    return json.dumps(json_safe(doc), indent=2, default=str, allow_nan=False)


def write_report(tables: list[ReportTable], out_dir: Path, runs: list[Run] | None = None,
                 claim: tuple[str, ...] = ()) -> list[Path]:
    """report.md, report.json and one csv per table, each written atomically; a file of that name that
    vla-bench did not write is never overwritten (``claim``: names the caller writes next, e.g. report.html)."""
    out_dir = output_folder(out_dir, "report")
    files = {"report.md": to_markdown(tables), "report.json": to_json(tables, runs)}
    files.update({f"{t.name}.csv": t.frame.to_csv(index=False) for t in tables})
    return write_outputs(out_dir, files, "report", claim)
