"""The report as ONE self-contained HTML file: tables with intervals and the published rows, plots drawn at
build time (matplotlib, Agg, inline SVG), deviations/warnings/errors, and an episode gallery.

Everything suite-specific comes from the suite's ``ReportLayout``: its tables, its ``plots`` (``rates``,
``chain_length``, ``breakdown``: generic functions of the layout) and ``plot_reference``. Nothing here names
a suite.

The file opens from disk without a server. Size: ``budget_mb`` (default 25 MB) caps the file; plots and
poster frames (small JPEGs) always go in, videos are embedded as base64 in gallery order while they fit, the
others are linked by their path relative to the report. The gallery shows the first ``failures`` failed and
``successes`` successful episodes with a video of each run (failures first) and says how many it left out;
videos use ``preload="none"`` so a linked one costs nothing until played.
"""
from __future__ import annotations

import base64
import datetime
import html
import io
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vla_bench import __version__, registry
from vla_bench.report import Run, ReportTable, merge_cells, layout_of, run_info, suite_tables, to_json
from vla_bench.suite import ReportLayout
from vla_bench.suite import Table as TableLayout
from vla_bench.types import EpisodeResult

MB = 1_000_000
RATE_METRICS = ("success", "mean")
RATE_PREFIXES = ("chain:", "flag:")


@dataclass
class HtmlOptions:
    reference: bool = True
    ci: bool = True
    failures: int = 12           # gallery: first N failed episodes with a video, per run
    successes: int = 6           # ... and first N successful ones
    budget_mb: float = 25.0      # the whole file; videos are embedded only while it stays under this
    embed_videos: bool = True    # False: always link videos (cheap report at the end of `eval`)
    posters: bool = True         # poster frame (first frame as a small JPEG) for every gallery video


@dataclass
class HtmlStats:
    bytes: int = 0
    videos_embedded: int = 0
    videos_linked: int = 0
    videos_missing: int = 0
    left_out: int = 0
    plots: int = 0
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------ page shell

CSS = """
:root{--ok:#1a7f37;--bad:#c62828;--err:#8e24aa;--mut:#666;--line:#ddd;--bg:#fafafa}
*{box-sizing:border-box}body{font:14px/1.45 system-ui,-apple-system,"DejaVu Sans",sans-serif;margin:0;color:#222}
header{background:#263238;color:#fff;padding:14px 24px}header h1{margin:0;font-size:20px}
header .meta{color:#b0bec5;font-size:12px}nav{padding:8px 24px;border-bottom:1px solid var(--line);background:#fff;
position:sticky;top:0;z-index:2}nav a{margin-right:14px}main{padding:8px 24px 40px;max-width:1400px}
h2{border-bottom:2px solid #263238;padding-bottom:4px;margin-top:32px}h3{margin:22px 0 8px}
table{border-collapse:collapse;margin:6px 0;font-variant-numeric:tabular-nums}
th,td{border:1px solid var(--line);padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#eceff1}td:first-child,th:first-child,td.txt{text-align:left}
tr.published td{color:#555;background:var(--bg)}
tr.published td:first-child{font-style:italic}.ci{color:var(--mut);font-size:11px;margin-left:4px}
.scroll{overflow-x:auto}.notes{margin:4px 0 10px 0;padding-left:18px;color:#444;font-size:13px}
.notes li.warn{color:#a15c00}.notes li.error{color:var(--bad)}figure.plot{margin:10px 0;display:inline-block;
vertical-align:top}figure.plot img{max-width:100%;border:1px solid var(--line);background:#fff}
figcaption{font-size:12px;color:var(--mut);max-width:760px}.gallery{display:flex;flex-wrap:wrap;gap:12px}
.card{width:300px;border:1px solid var(--line);border-radius:6px;padding:8px;background:#fff}
.card video{width:100%;background:#000;border-radius:4px}.card .noimg{height:120px;background:#eee;color:var(--mut);
display:flex;align-items:center;justify-content:center}.badge{display:inline-block;padding:0 6px;border-radius:8px;
color:#fff;font-size:12px}.badge.success{background:var(--ok)}.badge.failure{background:var(--bad)}
.badge.error{background:var(--err)}.card .id{font-weight:600}.card ol{padding-left:20px;margin:4px 0}
.card li.done{color:var(--ok)}.card li.failed{color:var(--bad);font-weight:600}.card li.unreached{color:#aaa}
.card .small{font-size:12px;color:var(--mut)}.filters button{margin-right:6px}
.gallery.only-failure .card.success,.gallery.only-success .card.failure,.gallery.only-success .card.error{display:none}
.runs td{white-space:normal}code{font-size:12px}
"""

JS = """
document.querySelectorAll('.filters').forEach(function (bar) {
  var gallery = document.getElementById(bar.dataset.gallery);
  bar.querySelectorAll('button').forEach(function (b) {
    b.addEventListener('click', function () {
      gallery.classList.remove('only-failure', 'only-success');
      if (b.dataset.show !== 'all') gallery.classList.add('only-' + b.dataset.show);
    });
  });
});
"""


from vla_bench.outcome import OUTCOME_CSS  # noqa: E402


def esc(x: Any) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def page(title: str, body: str, nav: list[tuple[str, str]] = (), data_json: str | None = None) -> str:
    links = "".join(f'<a href="#{esc(a)}">{esc(t)}</a>' for a, t in nav)
    now = datetime.datetime.now().isoformat(timespec="seconds")
    data = ""
    if data_json is not None:  # the report.json document, for anyone who wants the numbers from the page
        safe = data_json.replace("</", "<\\/")
        data = f'<script type="application/json" id="report-data">{safe}</script>'
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
            '<meta name="viewport" content="width=device-width, initial-scale=1"><link rel="icon" href="data:,">'
            f'<style>{CSS}{OUTCOME_CSS}</style></head><body><header><h1>{esc(title)}</h1><div class="meta">vla-bench '
            f'{esc(__version__)} &middot; built {esc(now)}</div></header>'
            + (f"<nav>{links}</nav>" if links else "") + f"<main>{body}</main>{data}<script>{JS}</script>"
            "</body></html>")


def _cell_html(text: Any) -> str:
    s = "" if text is None else str(text)
    main, sep, rest = s.partition(" [")
    return esc(main) + (f'<span class="ci">[{esc(rest)}</span>' if sep else "")


def _align(value: Any) -> str:
    s = "" if value is None else str(value)
    return "" if not s or s[0].isdigit() or s[0] in "–-.+" else ' class="txt"'


def table_html(t: ReportTable) -> str:
    head = "".join(f"<th>{esc(c)}</th>" for c in t.frame.columns)
    rows = []
    for i, rec in enumerate(t.frame.to_dict(orient="records")):
        pub = i < len(t.data) and bool(t.data[i].get("published"))
        cells = "".join(f"<td{_align(rec[c])}>{_cell_html(rec[c])}</td>" for c in t.frame.columns)
        rows.append(f'<tr class="{"published" if pub else "ours"}">{cells}</tr>')
    return (f'<div class="scroll"><table class="report" id="table-{esc(t.name)}"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(rows)}</tbody></table></div>')


def notes_html(notes: list[str], cls: str = "") -> str:
    items = "".join(f'<li class="{_note_class(n) or cls}">{esc(n)}</li>' for n in notes if n)
    return f'<ul class="notes">{items}</ul>' if items else ""


def _note_class(note: str) -> str:
    low = note.lower()
    if "error" in low:
        return "error"
    if "deviation" in low or "incomplete" in low or "stand-in" in low or "not comparable" in low:
        return "warn"
    return ""


# ------------------------------------------------------------------------------------------ plots

def _figure(width: float, height: float):
    from matplotlib.figure import Figure  # no pyplot: no global backend state; Figure renders with Agg/SVG

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def figure_html(fig, caption: str, stats: HtmlStats | None = None) -> str:
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "vla-bench"}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    if stats is not None:
        stats.plots += 1
    b64 = base64.b64encode(buf.getvalue()).decode()
    return (f'<figure class="plot"><img alt="{esc(caption)}" src="data:image/svg+xml;base64,{b64}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


OURS = ["#1565c0", "#ef6c00", "#2e7d32", "#6a1b9a", "#00838f", "#ad1457", "#4e342e", "#283593"]
PAPER = ["#9e9e9e", "#bdbdbd", "#757575", "#cfd8dc", "#8d6e63", "#b0bec5", "#616161", "#a1887f"]


def _is_rate(metric: str) -> bool:
    return metric in RATE_METRICS or metric.startswith(RATE_PREFIXES)


def _series_label(drow: dict[str, Any], spec: TableLayout, layout: ReportLayout) -> str:
    name = str(drow.get("Method", ""))
    if drow.get("published"):
        name += " (paper)"
    if spec.split_column and drow.get("split") not in (None, ""):
        name += f" {layout.split_titles.get(drow['split'], drow['split'])}"
    return name


def _wanted_reference(drow: dict[str, Any], layout: ReportLayout) -> bool:
    return layout.plot_reference is None or drow.get("Method") in layout.plot_reference


def _grouped_bars(ax, groups: list[str], series: list[tuple[str, list[dict | None], bool]], scale: float,
                  horizontal: bool = False) -> None:
    """``series``: (label, one cell per group, published). Our bars get Wilson whiskers; published ones are
    hatched grey without (the papers print no intervals)."""
    import numpy as np

    k = max(1, len(series))
    width = 0.8 / k
    pos = np.arange(len(groups))
    ours_i = paper_i = 0
    for j, (label, cells, published) in enumerate(series):
        vals = [c["value"] * scale if c and c.get("value") is not None else np.nan for c in cells]
        lo = [c["value"] - c["lo"] if c and c.get("lo") is not None else 0 for c in cells]
        hi = [c["hi"] - c["value"] if c and c.get("hi") is not None else 0 for c in cells]
        # max(0, .): a Wilson bound equals the rate up to float rounding at 0 % and 100 %
        err = None if published else np.clip(np.array([lo, hi]) * scale, 0, None)
        if published:
            color, hatch, paper_i = PAPER[paper_i % len(PAPER)], "//", paper_i + 1
        else:
            color, hatch, ours_i = OURS[ours_i % len(OURS)], None, ours_i + 1
        offs = pos - 0.4 + width * (j + 0.5)
        kw = dict(color=color, hatch=hatch, edgecolor="#444" if published else color, linewidth=0.5, label=label,
                  capsize=2, error_kw={"elinewidth": 0.8, "ecolor": "#222"})
        if horizontal:
            ax.barh(offs, vals, height=width, xerr=err, **kw)
        else:
            ax.bar(offs, vals, width=width, yerr=err, **kw)
    if horizontal:
        ax.set_yticks(pos, groups, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlim(0, scale)
        ax.grid(axis="x", alpha=0.3)
    else:
        ax.set_xticks(pos, groups, fontsize=9, rotation=30 if max(map(len, groups or [""])) > 8 else 0,
                      ha="right" if max(map(len, groups or [""])) > 8 else "center")
        ax.set_ylim(0, scale * 1.05)
        ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    if series:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False)


def plot_rates(spec: TableLayout, table: ReportTable, layout: ReportLayout, stats: HtmlStats) -> str:
    """One grouped bar chart of a summary table's rate columns: ours with Wilson whiskers beside the
    published rows named by ``layout.plot_reference``."""
    cols = [c for c in spec.columns if _is_rate(c.metric) and c.title in table.frame.columns]
    rows = [d for d in table.data if not d.get("published") or _wanted_reference(d, layout)]
    cols = [c for c in cols if any(isinstance(d.get(c.title), dict) and d[c.title].get("value") is not None
                                   for d in rows)]
    if not cols or not any(not d.get("published") for d in rows):
        return ""
    pct = all(c.pct for c in cols)
    series = [(_series_label(d, spec, layout), [d.get(c.title) for c in cols], bool(d.get("published")))
              for d in rows]
    fig = _figure(min(4 + 0.35 * len(cols) * len(series), 13), 3.6)
    ax = fig.add_subplot()
    _grouped_bars(ax, [c.title for c in cols], series, 100.0 if pct else 1.0)
    ax.set_ylabel("success (%)" if pct else "rate")
    ax.set_title(spec.title, fontsize=11)
    return figure_html(fig, f"{spec.title}: our runs with Wilson 95% whiskers; published rows hatched.", stats)


def _exact_lengths(results: list[EpisodeResult], chain_length: int) -> list[dict[str, Any]]:
    from vla_bench.metrics import Rate

    lengths = [min(int(e.subtasks_completed), chain_length) for e in results]
    out = []
    for k in range(chain_length + 1):
        r = Rate(sum(x == k for x in lengths), len(lengths))
        lo, hi = r.ci
        out.append({"value": r.value, "lo": lo, "hi": hi})
    return out


def plot_chain_length(layout: ReportLayout, runs: list[Run], tables: list[ReportTable], stats: HtmlStats) -> str:
    """How many subtasks in a row each episode completed (0..L): ours with Wilson whiskers, and the
    published rows' distribution where the summary table maps every ``chain:i`` column to the paper."""
    L = layout.chain_length
    if L <= 1:
        return ""
    series = []
    for (label, split), results in merge_cells(runs).items():
        if results:
            avg = sum(min(int(e.subtasks_completed), L) for e in results) / len(results)
            name = f"{label} {layout.split_titles.get(split, split)} (avg {avg:.2f}, n={len(results)})"
            series.append((name, _exact_lengths(results, L), False))
    for spec, table in zip(layout.tables, tables):
        chain_cols = {int(c.metric[6:]): c.title for c in spec.columns if c.metric.startswith("chain:")}
        if spec.kind != "summary" or sorted(chain_cols) != list(range(1, L + 1)):
            continue
        for d in table.data:
            if not d.get("published") or not _wanted_reference(d, layout):
                continue
            vals = [1.0] + [(d.get(chain_cols[i]) or {}).get("value") for i in range(1, L + 1)] + [0.0]
            if any(v is None for v in vals):
                continue
            series.append((_series_label(d, spec, layout), [{"value": vals[k] - vals[k + 1]} for k in range(L + 1)],
                           True))
        break
    if not series:
        return ""
    fig = _figure(min(4.5 + 0.3 * (L + 1) * len(series), 13), 3.4)
    ax = fig.add_subplot()
    _grouped_bars(ax, [str(k) for k in range(L + 1)], series, 100.0)
    ax.set_xlabel("subtasks completed in a row")
    ax.set_ylabel("episodes (%)")
    ax.set_title("Chain length distribution", fontsize=11)
    return figure_html(fig, "Fraction of episodes that completed exactly k subtasks in a row (ours: Wilson 95% "
                            "whiskers; published: derived from the paper's k-in-a-row rates).", stats)


def plot_breakdown(spec: TableLayout, table: ReportTable, layout: ReportLayout, stats: HtmlStats) -> str:
    """One horizontal bar per task (per_task) or subtask (per_subtask), one colour per method and split."""
    head = "Subtask" if spec.kind == "per_subtask" else "Task"
    by_series: dict[str, dict[str, dict]] = defaultdict(dict)
    groups: dict[str, None] = {}
    splits = {d.get("split") for d in table.data}
    for d in table.data:
        name = str(d.get(head))
        if len(splits) > 1 and spec.kind == "per_task":
            name = f"{layout.split_titles.get(d.get('split'), d.get('split'))}: {name}"
        groups.setdefault(name)
        label = str(d.get("Method"))
        if len(splits) > 1 and spec.kind == "per_subtask":
            label += f" {layout.split_titles.get(d.get('split'), d.get('split'))}"
        by_series[label][name] = d.get("Success")
    if not groups:
        return ""
    names = list(groups)
    series = [(label, [cells.get(n) for n in names], False) for label, cells in by_series.items()]
    fig = _figure(9, min(1.2 + 0.22 * len(names) * max(1, len(series) * 0.7), 40))
    ax = fig.add_subplot()
    _grouped_bars(ax, [n if len(n) <= 60 else n[:57] + "..." for n in names], series, 100.0, horizontal=True)
    ax.set_xlabel("success (%)")
    ax.set_title(spec.title, fontsize=11)
    what = "attempts: episodes that reached the subtask" if spec.kind == "per_subtask" else "episodes of the task"
    return figure_html(fig, f"{spec.title} (Wilson 95% whiskers; {what}).", stats)


def suite_plots(layout: ReportLayout, runs: list[Run], tables: list[ReportTable], stats: HtmlStats) -> str:
    parts = []
    for spec, table in zip(layout.tables, tables):
        if "rates" in layout.plots and spec.kind == "summary":
            parts.append(plot_rates(spec, table, layout, stats))
    if "chain_length" in layout.plots:
        parts.append(plot_chain_length(layout, runs, tables, stats))
    for spec, table in zip(layout.tables, tables):
        if "breakdown" in layout.plots and spec.kind in ("per_task", "per_subtask"):
            parts.append(plot_breakdown(spec, table, layout, stats))
    return "".join(parts)


# ------------------------------------------------------------------------------------------ gallery

def outcome(e: EpisodeResult) -> str:
    return "error" if e.error is not None else ("success" if e.success else "failure")


def video_file(run: Run, e: EpisodeResult) -> Path | None:
    """The episode's mp4: in the run's videos/ folder (survives moving the run), else the stored path."""
    if not e.video:
        return None
    p = Path(e.video)
    for cand in (run.path / "videos" / p.name, p, run.path / p):
        if cand.is_file():
            return cand
    return None


def poster(path: Path, width: int = 280) -> str | None:
    """The first frame as a small JPEG data URI (None when the file cannot be decoded)."""
    try:
        import imageio.v2 as imageio
        from PIL import Image

        with imageio.get_reader(str(path), format="FFMPEG") as reader:
            frame = next(iter(reader))
        img = Image.fromarray(frame).convert("RGB")
        img.thumbnail((width, width))
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=70)
        return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()
    except Exception:  # a broken video must not break the report
        return None


def episode_specs(run: Run) -> dict[str, Any]:
    """The run's episode specs (instructions) if its suite is installed and lists them cheaply; else {}."""
    try:
        suite = registry.make_suite(run.manifest.suite_ref or run.suite, **run.manifest.suite_options)
        return {s.episode_id: s for s in suite.episodes(run.manifest.split)}
    except Exception:
        return {}


def gallery_selection(results: list[EpisodeResult], failures: int, successes: int):
    with_video = [e for e in results if e.video]
    bad = [e for e in with_video if outcome(e) != "success"]
    good = [e for e in with_video if outcome(e) == "success"]
    return bad[:failures] + good[:successes], len(bad), len(good)


def _chain_html(e: EpisodeResult, spec: Any) -> str:
    spec_chain = list(getattr(spec, "subtasks", ()) or ())
    chain = list(e.metrics.get("chain") or [s.name for s in e.subtasks] or spec_chain)
    instr = list(getattr(spec, "instructions", ()) or ())
    if spec_chain and chain[: len(spec_chain)] != spec_chain[: len(chain)]:
        instr = []  # the stored episode is not the suite's episode of that id (another suite version): no text
    if len(chain) <= 1:
        text = instr[0] if instr else (chain[0] if chain else e.task)
        return f'<div class="instr">&ldquo;{esc(text)}&rdquo;</div>'
    done = int(e.subtasks_completed)
    failed = e.metrics.get("failed_subtask")
    items = []
    for i, name in enumerate(chain):
        cls = "done" if i < done else ("failed" if i == done and outcome(e) != "success" else "unreached")
        mark = {"done": "&#10003; ", "failed": "&#10007; ", "unreached": ""}[cls]
        say = instr[i] if i < len(instr) else ""
        items.append(f'<li class="{cls}" title="{esc(name)}">{mark}{esc(say or name)}'
                     + (f' <span class="small">({esc(name)})</span>' if say else "") + "</li>")
    head = ""
    if outcome(e) != "success":
        name = failed or (chain[done] if done < len(chain) else None)
        head = f'<div class="small">failed at subtask {done + 1}/{len(chain)}: <b>{esc(name)}</b></div>' if name else ""
    return head + f"<ol>{''.join(items)}</ol>"


def gallery_html(run: Run, opts: HtmlOptions, out_dir: Path, stats: HtmlStats, embed: list, number: int) -> str:
    chosen, n_bad, n_good = gallery_selection(run.results, opts.failures, opts.successes)
    if not chosen:
        return ""
    specs = episode_specs(run)
    gid = f"gallery-{number}"
    cards = []
    for e in chosen:
        path = video_file(run, e)
        o = outcome(e)
        if path is None:
            stats.videos_missing += 1
            media = f'<div class="noimg">video missing: {esc(Path(e.video).name)}</div>'
        else:
            post = poster(path) if opts.posters else None
            rel = os.path.relpath(path.resolve(), out_dir.resolve())
            slot = f"@@VIDEO{len(embed)}@@"
            embed.append((path, rel, slot))
            media = ('<video controls preload="none" loading="lazy" playsinline'
                     + (f' poster="{post}"' if post else "")
                     + f'><source src="{slot}" type="video/mp4">your browser cannot play mp4</video>')
        first = (e.error or "").strip().splitlines()[:1]
        err = f'<div class="small">error: {esc(first[0][:300])}</div>' if first else ""
        cards.append(f'<div class="card {o}" data-episode="{esc(e.episode_id)}">{media}'
                     f'<div><span class="id">{esc(e.episode_id)}</span> <span class="badge {o}">{o}</span> '
                     f'<span class="small">{esc(e.task)} &middot; {e.steps} steps</span></div>'
                     f"{_chain_html(e, specs.get(e.episode_id))}{err}</div>")
    shown_bad = sum(outcome(e) != "success" for e in chosen)
    left = (n_bad - shown_bad) + (n_good - (len(chosen) - shown_bad))
    stats.left_out += left
    note = (f"Showing {shown_bad} of {n_bad} failed and {len(chosen) - shown_bad} of {n_good} successful episodes "
            f"with a video (failures first)" + (f"; {left} more are in {esc(run.path.name)}/videos/." if left else "."))
    filters = (f'<div class="filters" data-gallery="{gid}"><button data-show="all">all</button>'
               f'<button data-show="failure">failures</button><button data-show="success">successes</button></div>')
    return (f"<h3>Episodes: {esc(run.label)} ({esc(run.path.name)})</h3><p class=\"small\">{note}</p>{filters}"
            f'<div class="gallery" id="{gid}">{"".join(cards)}</div>')


def _fill_videos(doc: str, embed: list, opts: HtmlOptions, stats: HtmlStats) -> str:
    """Every video linked by relative path, then embedded instead, in gallery order, while the file stays
    within the budget (exact: sizes are counted in bytes of the final text)."""
    budget = int(opts.budget_mb * MB)
    links = ["/".join(esc(part) for part in Path(rel).parts) for _, rel, _ in embed]
    size = len(doc.encode()) + sum(len(link.encode()) - len(slot) for link, (_, _, slot) in zip(links, embed))
    for (path, _, slot), link in zip(embed, links):
        src = link
        if opts.embed_videos:
            n = path.stat().st_size
            extra = len("data:video/mp4;base64,") + 4 * ((n + 2) // 3) - len(link.encode())
            if size + extra <= budget:
                src = "data:video/mp4;base64," + base64.b64encode(path.read_bytes()).decode()
                size += extra
        if src is link:
            stats.videos_linked += 1
        else:
            stats.videos_embedded += 1
        doc = doc.replace(slot, src, 1)
    return doc


# ------------------------------------------------------------------------------------------ the report

def _errors_html(runs: list[Run], limit: int = 30) -> str:
    rows = []
    total = 0
    for r in runs:
        for e in r.results:
            if e.error is None:
                continue
            total += 1
            if len(rows) < limit:
                first = (e.error.strip().splitlines() or [""])[0][:300]
                rows.append(f"<tr><td>{esc(r.path.name)}</td><td>{esc(e.episode_id)}</td><td>{esc(e.task)}</td>"
                            f'<td>{e.attempt}</td><td class="txt" style="white-space:normal">{esc(first)}</td></tr>')
    if not total:
        return ""
    more = f"<p class=\"small\">{total - len(rows)} more errored episodes not listed.</p>" if total > len(rows) else ""
    return (f"<h3>Errored episodes ({total}; they count as failures)</h3><div class=\"scroll\"><table class=\"errors\">"
            "<thead><tr><th>run</th><th>episode</th><th>task</th><th>attempt</th><th>error</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table></div>{more}")


def _runs_html(runs: list[Run]) -> str:
    rows = []
    for r in runs:
        i = run_info(r)
        devs = "; ".join(i["deviations"]) or "none"
        rows.append(f"<tr><td>{esc(i['name'])}</td><td>{esc(i['suite'])}</td><td>{esc(i['split'])}</td>"
                    f"<td>{esc(i['label'])}</td><td><code>{esc(i['protocol_fingerprint'])}</code></td>"
                    f"<td>{i['episodes']}/{esc(i['episodes_requested'])}</td><td>{i['successes']}</td>"
                    f"<td>{i['errors']}</td><td style=\"text-align:left\">{esc(devs)}</td></tr>")
    return ("<h2 id=\"runs\">Runs</h2><div class=\"scroll\"><table class=\"runs\"><thead><tr><th>run</th><th>suite</th>"
            "<th>split</th><th>label</th><th>protocol fingerprint</th><th>episodes</th><th>successes</th>"
            f"<th>errors</th><th>deviations</th></tr></thead><tbody>{''.join(rows)}</tbody></table></div>")


def build_html(runs: list[Run], out_path: Path, opts: HtmlOptions | None = None) -> tuple[str, HtmlStats]:
    """The page for ``runs``, as it will be written to ``out_path`` (linked videos are relative to it)."""
    from vla_bench.types import VlaBenchError

    if not runs:
        raise VlaBenchError("no run directories given")
    opts = opts or HtmlOptions()
    out_dir = Path(out_path).parent
    stats = HtmlStats()
    by_suite: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        by_suite[r.suite].append(r)
    body, nav, all_tables, embed = [_runs_html(runs)], [("runs", "Runs")], [], []
    number = {id(r): i for i, r in enumerate(runs)}
    for suite, rs in by_suite.items():
        layout = layout_of(rs[0])
        tables = suite_tables(layout, rs, opts.reference, opts.ci)
        all_tables += tables
        anchor = f"suite-{suite}"
        nav.append((anchor, suite))
        part = [f'<section class="suite" id="{esc(anchor)}"><h2>{esc(suite)}</h2>']
        for t in tables:
            if t.frame.empty:
                continue
            part.append(f"<h3>{esc(t.title or t.name)}</h3>{table_html(t)}{notes_html(t.notes)}")
        from vla_bench.outcome import outcomes_html

        part.append(outcomes_html(layout, rs, tables, out_dir, video_file))  # stacked bars, links to videos
        part.append(f'<h3>Plots</h3><div class="plots">{suite_plots(layout, rs, tables, stats)}</div>')
        part.append(_errors_html(rs))
        part += [gallery_html(r, opts, out_dir, stats, embed, number[id(r)]) for r in rs]
        part.append("</section>")
        body.append("".join(part))
    data = to_json(all_tables, runs)
    title = "vla-bench report: " + ", ".join(f"{s} ({len(rs)} run{'s' if len(rs) > 1 else ''})"
                                             for s, rs in by_suite.items())
    budget_note = (f'<p class="small" id="size-note">Size budget {opts.budget_mb:.3g} MB: plots and poster frames are '
                   f"inline; videos are embedded while the file stays under the budget, the others are linked by "
                   f"path relative to this file (keep the run folders beside it).</p>")
    doc = page(title, budget_note + "".join(body), nav, data)
    doc = _fill_videos(doc, embed, opts, stats)
    stats.bytes = len(doc.encode())
    return doc, stats


def write_html(runs: list[Run], out_path: Path, opts: HtmlOptions | None = None) -> tuple[Path, HtmlStats]:
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    doc, stats = build_html(runs, out_path, opts)
    from vla_bench.fileio import atomic_write

    atomic_write(out_path, doc)
    return out_path, stats


__all__ = ["HtmlOptions", "HtmlStats", "build_html", "write_html", "page", "table_html", "figure_html"]
