"""`vla-bench compare RUN_A RUN_B`: is B better than A on the same episodes?

Only runs with the same suite and protocol fingerprint are compared, and only over the episodes both
finished (errored episodes count as failures, as in the report). Paired statistics, B − A:

* success: exact McNemar test (two-sided binomial test on the discordant pairs, ``scipy.stats.binomtest``)
  and Newcombe's hybrid-score interval for a paired difference of proportions (Newcombe 1998, method 10);
* mean subtasks in a row (suites whose layout has ``chain_length > 1``, e.g. CALVIN's Avg. Len.): paired t
  interval and p-value, and a paired bootstrap percentile interval (10,000 resamples, fixed seed);
* the same success statistics per task (p-values not adjusted for multiple comparisons).

`vla-bench robustness BASE_RUN PERTURBED_RUN...` (:func:`robustness_table`): one policy on a base split and
perturbations of it (runs of different protocols): base success, each perturbed success and the drop, paired
where episodes start from the same state (:func:`episode_pairs`), unpaired (Newcombe's hybrid score interval
for independent proportions, Fisher's exact test) where they do not; the suite's published rows beside it
(``ReportLayout.robustness_reference``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vla_bench.metrics import (  # noqa: F401  (the tests live beside wilson; compare.X kept for callers)
    BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, Z95, fisher_exact, mcnemar_exact, newcombe_paired, newcombe_unpaired,
    paired_bootstrap, paired_t, wilson,
)
from vla_bench.report import Run, json_safe, layout_of, load_runs, output_folder, run_info
from vla_bench.store import Manifest
from vla_bench.types import EpisodeResult, VlaBenchError

COMPARE_SCHEMA_VERSION = 1


def paired_success(pairs: list[tuple[EpisodeResult, EpisodeResult]]) -> dict[str, Any]:
    sa = [bool(a.success) for a, _ in pairs]
    sb = [bool(b.success) for _, b in pairs]
    both = sum(x and y for x, y in zip(sa, sb))
    a_only = sum(x and not y for x, y in zip(sa, sb))
    b_only = sum(y and not x for x, y in zip(sa, sb))
    n = len(pairs)
    neither = n - both - a_only - b_only
    lo, hi = newcombe_paired(both, a_only, b_only, neither)
    ka, kb = both + a_only, both + b_only
    return {"n": n, "a": {"successes": ka, "rate": ka / n if n else None},
            "b": {"successes": kb, "rate": kb / n if n else None},
            "diff": (kb - ka) / n if n else None, "ci": [lo, hi], "ci_method": "newcombe-paired-95",
            "both": both, "a_only": a_only, "b_only": b_only, "neither": neither,
            "p_value": mcnemar_exact(a_only, b_only), "test": "mcnemar-exact"}


@dataclass
class Comparison:
    a: Run
    b: Run
    shared: list[tuple[EpisodeResult, EpisodeResult]]
    only_a: int
    only_b: int
    chain_length: int
    success: dict[str, Any] = field(default_factory=dict)
    chain: dict[str, Any] | None = None
    per_task: list[dict[str, Any]] = field(default_factory=list)
    outcomes: dict[str, Any] | None = None  # where B's outcomes went relative to A's (vla_bench.outcome)

    @property
    def names(self) -> tuple[str, str]:
        la, lb = self.a.label, self.b.label
        if la == lb:
            la, lb = f"{la} ({self.a.path.name})", f"{lb} ({self.b.path.name})"
        return f"A: {la}", f"B: {lb}"

    def to_dict(self) -> dict[str, Any]:
        ra, rb = run_info(self.a), run_info(self.b)
        errs = {"a": sum(x.error is not None for x, _ in self.shared),
                "b": sum(y.error is not None for _, y in self.shared)}
        return json_safe({
            "schema_version": COMPARE_SCHEMA_VERSION, "kind": "compare",
            "a": {**ra, "name_in_report": self.names[0]}, "b": {**rb, "name_in_report": self.names[1]},
            "suite": self.a.suite, "split": self.a.manifest.split,
            "protocol_fingerprint": self.a.manifest.protocol_fingerprint,
            "episodes_compared": len(self.shared), "episodes_only_a": self.only_a, "episodes_only_b": self.only_b,
            "errors_in_compared": errs, "success": self.success, "chain": self.chain, "per_task": self.per_task,
            "outcomes": self.outcomes, "policy_differences": policy_differences(self.a, self.b),
            "bootstrap": {"seed": BOOTSTRAP_SEED, "resamples": BOOTSTRAP_RESAMPLES},
        })


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def policy_differences(a: Run, b: Run) -> list[str]:
    """What the two runs' policies differ in, besides the episodes: the policy's name and every setting it was
    run with (its options, and what the worker resolved them to), e.g. ``decoding.temperature: A 0.0, B 1.0``. A
    comparison's arms should differ only in what is compared; this makes any other difference visible."""
    def settings(run: Run) -> dict[str, Any]:
        m = run.manifest
        built = m.policy_built or {}
        opts = {k: v for k, v in ((built.get("options") or (m.policy_config or {}).get("options") or {}).items())
                if k != "resolved" and v is not None}
        return {"policy": m.policy, **_flat(opts), **_flat((built.get("options") or {}).get("resolved") or {})}

    return _differences(settings(a), settings(b))


def _differences(pa: dict[str, Any], pb: dict[str, Any], limit: int | None = None, width: int = 60) -> list[str]:
    """``key: A value, B value`` for each key whose values differ, in first-seen order (at most ``limit``)."""
    keys = [k for k in dict.fromkeys([*pa, *pb]) if pa.get(k) != pb.get(k)]
    out = [f"{k}: A {json.dumps(pa.get(k), default=str)[:width]}, B {json.dumps(pb.get(k), default=str)[:width]}"
           for k in keys[:limit]]
    return out + ([f"... and {len(keys) - limit} more"] if limit is not None and len(keys) > limit else [])


def _protocol_diff(a: Manifest, b: Manifest) -> list[str]:
    return _differences(dict(sorted(a.protocol.items())), dict(sorted(b.protocol.items())), limit=8, width=80)


def check_comparable(a: Run, b: Run) -> None:
    """Refuse, saying why, to compare runs of different suites or protocols."""
    if a.suite != b.suite:
        raise VlaBenchError(f"refusing to compare runs of different suites: {a.path} is {a.suite}, "
                            f"{b.path} is {b.suite}")
    fa, fb = a.manifest.protocol_fingerprint, b.manifest.protocol_fingerprint
    if not fa or not fb:
        missing = a.path if not fa else b.path
        raise VlaBenchError(f"refusing to compare: {missing} records no protocol fingerprint")
    if fa != fb:
        lines = [f"  A {a.path}: fingerprint {fa}, split {a.manifest.split}, deviations: "
                 f"{'; '.join(a.manifest.deviations) or 'none'}",
                 f"  B {b.path}: fingerprint {fb}, split {b.manifest.split}, deviations: "
                 f"{'; '.join(b.manifest.deviations) or 'none'}"]
        diff = _protocol_diff(a.manifest, b.manifest)
        if diff:
            lines.append("  protocol differences: " + "; ".join(diff))
        raise VlaBenchError("refusing to compare runs with different protocols (their numbers are not measured "
                            "the same way):\n" + "\n".join(lines))


def run_chain_length(run: Run) -> int:
    """The suite layout's chain length, or the shorter one the run's protocol records (a suite option that cuts
    every chain, e.g. CALVIN's ``chain_length=1``: its Avg. Len. is out of that)."""
    full = layout_of(run).chain_length
    own = (run.manifest.protocol.get("constants") or {}).get("chain_length")
    return int(own) if isinstance(own, int) and not isinstance(own, bool) and 1 <= own < full else full


def compare_runs(a: Run, b: Run) -> Comparison:
    check_comparable(a, b)
    ra = {e.episode_id: e for e in a.results}
    rb = {e.episode_id: e for e in b.results}
    ids = sorted(set(ra) & set(rb), key=lambda i: ra[i].index)
    if not ids:
        raise VlaBenchError(f"refusing to compare: {a.path} ({len(ra)} episodes) and {b.path} ({len(rb)} episodes) "
                            "share no finished episode")
    shared = [(ra[i], rb[i]) for i in ids]
    L = run_chain_length(a)
    cmp = Comparison(a, b, shared, len(ra) - len(ids), len(rb) - len(ids), L)
    cmp.success = paired_success(shared)
    if L > 1:
        x = np.array([min(int(p.subtasks_completed), L) for p, _ in shared], float)
        y = np.array([min(int(q.subtasks_completed), L) for _, q in shared], float)
        mean, ci, p = paired_t(x, y)
        cmp.chain = {"chain_length": L, "a": float(x.mean()), "b": float(y.mean()), "diff": mean,
                     "ci": list(ci), "ci_method": "paired-t-95", "p_value": p, "test": "paired-t",
                     "bootstrap_ci": list(paired_bootstrap(x, y))}
    tasks: dict[str, list] = {}
    for pa, pb in shared:
        tasks.setdefault(pa.task, []).append((pa, pb))
    cmp.per_task = [{"task": t, **paired_success(ps)} for t, ps in tasks.items()]
    layout = layout_of(a)
    if layout.outcomes:
        from vla_bench.outcome import transitions

        cmp.outcomes = transitions(shared, layout)
    return cmp


def outcome_rows(c: Comparison) -> list[dict[str, Any]]:
    """Rows: A's outcome; columns: B's outcome on the same episodes (counts); the diagonal did not move."""
    o = c.outcomes or {}
    cats, names = o.get("categories", []), o.get("titles", {})
    la, lb = c.names
    return [{f"{la} \\ {lb}": names.get(a, a), **{names.get(b, b): o["counts"][a][b] for b in cats},
             "moved": sum(n for b, n in o["counts"][a].items() if b != a)} for a in cats if a in o.get("counts", {})]


def compare_paths(a: str | Path, b: str | Path) -> Comparison:
    ra, rb = load_runs([a, b])
    return compare_runs(ra, rb)


# ------------------------------------------------------------------------------------------ output

def _pct(v: float | None) -> str:
    return "–" if v is None or v != v else f"{100 * v:.1f}%"


def _pts(v: float | None) -> str:
    return "–" if v is None or v != v else f"{100 * v:+.1f}"


def _p(v: float | None) -> str:
    if v is None or v != v:
        return "–"
    return f"{v:.2g}" if v < 0.001 else f"{v:.3f}"


def summary_rows(c: Comparison) -> list[dict[str, str]]:
    la, lb = c.names
    s = c.success
    rows = [{"Metric": "Success", la: f"{_pct(s['a']['rate'])} ({s['a']['successes']}/{s['n']})",
             lb: f"{_pct(s['b']['rate'])} ({s['b']['successes']}/{s['n']})",
             "B − A": f"{_pts(s['diff'])} pts", "95% CI": f"[{_pts(s['ci'][0])}, {_pts(s['ci'][1])}] (Newcombe paired)",
             "Test": f"McNemar exact p={_p(s['p_value'])} (A only {s['a_only']}, B only {s['b_only']})"}]
    if c.chain:
        ch = c.chain
        rows.append({"Metric": f"Avg. Len. (0–{ch['chain_length']})", la: f"{ch['a']:.3f}", lb: f"{ch['b']:.3f}",
                     "B − A": f"{ch['diff']:+.3f}",
                     "95% CI": f"[{ch['ci'][0]:+.3f}, {ch['ci'][1]:+.3f}] (paired t); "
                               f"[{ch['bootstrap_ci'][0]:+.3f}, {ch['bootstrap_ci'][1]:+.3f}] (bootstrap)",
                     "Test": f"paired t p={_p(ch['p_value'])}"})
    return rows


def task_rows(c: Comparison) -> list[dict[str, Any]]:
    la, lb = c.names
    return [{"Task": t["task"], "N": t["n"], la: _pct(t["a"]["rate"]), lb: _pct(t["b"]["rate"]),
             "B − A (pts)": _pts(t["diff"]), "95% CI": f"[{_pts(t['ci'][0])}, {_pts(t['ci'][1])}]",
             "A only": t["a_only"], "B only": t["b_only"], "McNemar p": _p(t["p_value"])} for t in c.per_task]


def notes(c: Comparison) -> list[str]:
    la, lb = c.names
    out = [f"{la} ({c.a.path}), {lb} ({c.b.path}); suite {c.a.suite}, split {c.a.manifest.split}, "
           f"protocol fingerprint {c.a.manifest.protocol_fingerprint}.",
           f"{len(c.shared)} episodes finished by both runs are compared pairwise"
           + (f"; left out: {c.only_a} only in A, {c.only_b} only in B." if c.only_a or c.only_b else ".")]
    diff = policy_differences(c.a, c.b)
    if diff and c.a.manifest.policy == c.b.manifest.policy:  # one policy's two settings: say all it differs in
        out.append(f"The policies differ in {len(diff)} setting(s): " + "; ".join(diff[:12])
                   + (f"; and {len(diff) - 12} more (compare.json)" if len(diff) > 12 else "")
                   + ". Arms of a comparison should differ only in what is compared.")
    ea = sum(x.error is not None for x, _ in c.shared)
    eb = sum(y.error is not None for _, y in c.shared)
    if ea or eb:
        out.append(f"Errored episodes count as failures: {ea} in A, {eb} in B among the compared ones.")
    devs = c.a.manifest.deviations
    devs_b = c.b.manifest.deviations
    if devs and devs == devs_b:
        out.append("Both runs deviate from the official protocol in the same way: " + "; ".join(devs))
    else:  # the same protocol, but a run's own deviation (e.g. episodes in its training data)
        for name, d in ((la, devs), (lb, devs_b)):
            if d:
                out.append(f"{name} deviates from the official protocol: " + "; ".join(d))
    out.append("Per-task p-values are not adjusted for multiple comparisons. With few discordant pairs the "
               "Newcombe interval can exclude 0 while the exact McNemar p is above 0.05: the exact test is the "
               "conservative one.")
    if c.chain:
        out.append(f"Bootstrap: {BOOTSTRAP_RESAMPLES} paired resamples, seed {BOOTSTRAP_SEED}.")
    return out


def to_markdown(c: Comparison) -> str:
    import pandas as pd

    la, lb = c.names
    md = dict(index=False, disable_numparse=True)
    parts = [f"### Compare: {lb} vs {la}\n", pd.DataFrame(summary_rows(c)).to_markdown(**md), "",
             "\n".join(f"- {n}" for n in notes(c)), "", "### Per task\n",
             pd.DataFrame(task_rows(c)).to_markdown(**md), ""]
    if c.outcomes:
        parts += ["### Where outcomes moved (rows: A's outcome, columns: B's on the same episodes)\n",
                  pd.DataFrame(outcome_rows(c)).to_markdown(**md), ""]
    return "\n".join(parts)


def to_json(c: Comparison) -> str:
    return json.dumps(c.to_dict(), indent=2, allow_nan=False)


def _plot(c: Comparison) -> str:
    from vla_bench.html_report import _figure, figure_html

    tasks = c.per_task
    fig = _figure(8, min(1.4 + 0.28 * len(tasks), 30))
    ax = fig.add_subplot()
    ys = np.arange(len(tasks))
    d = np.array([100 * t["diff"] for t in tasks])
    lo = np.array([100 * t["ci"][0] for t in tasks])
    hi = np.array([100 * t["ci"][1] for t in tasks])
    colors = ["#2e7d32" if low > 0 else "#c62828" if high < 0 else "#546e7a" for low, high in zip(lo, hi)]
    ax.errorbar(d, ys, xerr=np.array([d - lo, hi - d]), fmt="none", ecolor="#555", elinewidth=1, capsize=2)
    ax.scatter(d, ys, c=colors, zorder=3, s=18)
    ax.axvline(0, color="#222", linewidth=0.8)
    ax.set_yticks(ys, [t["task"][:50] for t in tasks], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(-100, 100)
    ax.set_xlabel("success B − A (points)")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title("Per-task success difference (Newcombe paired 95% CI)", fontsize=11)
    return figure_html(fig, "Per task: B − A success with a paired 95% interval; green/red where the interval "
                            "excludes 0.")


def to_html(c: Comparison) -> str:
    import pandas as pd

    from vla_bench.html_report import notes_html, page
    from vla_bench.report import ReportTable

    la, lb = c.names
    summary = ReportTable("compare", pd.DataFrame(summary_rows(c)), title="Summary")
    per = ReportTable("compare_per_task", pd.DataFrame(task_rows(c)), title="Per task")
    from vla_bench.html_report import table_html

    body = (f"<h2>{_esc(lb)} vs {_esc(la)}</h2>{table_html(summary)}{notes_html(notes(c))}"
            f"<h3>Per task</h3>{_plot(c)}{table_html(per)}")
    if c.outcomes:
        moved = ReportTable("compare_outcomes", pd.DataFrame(outcome_rows(c)), title="Where outcomes moved")
        body += ("<h3>Where outcomes moved</h3><p>Rows: A's outcome of an episode; columns: B's outcome of the same "
                 f"episode.</p>{table_html(moved)}")
    return page(f"vla-bench compare: {lb} vs {la}", body, data_json=to_json(c))


def _esc(x: Any) -> str:
    from vla_bench.html_report import esc

    return esc(x)


def write(c: Comparison, out_dir: Path) -> list[Path]:
    out_dir = output_folder(out_dir, "compare")
    from vla_bench.fileio import write_outputs

    return write_outputs(out_dir, {"compare.md": to_markdown(c), "compare.json": to_json(c),
                                   "compare.html": to_html(c)}, "comparison")


# ------------------------------------------------------------------------------------------ robustness

ROBUSTNESS_SCHEMA_VERSION = 1


def _init_digest(run: Run, task: str) -> str | None:
    digests = (run.manifest.protocol.get("constants") or {}).get("init_state_digests") or {}
    return digests.get(task)


def episode_pairs(base: Run, other: Run) -> list[tuple[EpisodeResult, EpisodeResult]]:
    """Episodes of the two runs that start from the same state, matched by episode id.

    Runs of one protocol fingerprint pair every shared episode id (as ``compare`` does). Runs of different
    protocols (a split and its perturbation) pair an episode id only when its task is the same in both and
    both protocols declare the same init-state digest for that task (``constants["init_state_digests"]``,
    ``{task: digest}``); a suite that declares none gets unpaired statistics."""
    ra = {e.episode_id: e for e in base.results}
    same = base.manifest.protocol_fingerprint == other.manifest.protocol_fingerprint
    out = []
    for e in sorted(other.results, key=lambda x: x.index):
        a = ra.get(e.episode_id)
        if a is None:
            continue
        if same or (a.task == e.task and _init_digest(base, a.task) is not None
                    and _init_digest(base, a.task) == _init_digest(other, e.task)):
            out.append((a, e))
    return out


def _policy_identity(run: Run) -> tuple:
    m = run.manifest
    return m.policy, json.dumps(m.policy_config, sort_keys=True, default=str)


def check_robustness_runs(base: Run, perturbed: list[Run]) -> None:
    """One policy, one suite, the same suite options and deviations; different splits."""
    if not perturbed:
        raise VlaBenchError("robustness: name at least one perturbed run after the base run")
    for r in perturbed:
        if r.suite != base.suite:
            raise VlaBenchError(f"robustness: {r.path} is suite {r.suite}, the base run {base.path} is {base.suite}")
        if _policy_identity(r) != _policy_identity(base):
            raise VlaBenchError(f"robustness: {r.path} evaluated policy {r.manifest.policy!r} "
                                f"{r.manifest.policy_config}, the base run {base.path} "
                                f"{base.manifest.policy!r} {base.manifest.policy_config}; "
                                "a robustness table is about one policy")
        for key in ("suite_options", "deviations"):
            va, vb = getattr(base.manifest, key), getattr(r.manifest, key)
            if va != vb:
                raise VlaBenchError(f"robustness: {key} differ (their numbers are not measured the same way): "
                                    f"base {base.path}: {va}; {r.path}: {vb}")


@dataclass
class Robustness:
    base: Run
    perturbed: list[Run]
    base_stats: dict[str, Any]
    rows: list[dict[str, Any]]
    reference: list[dict[str, Any]] = field(default_factory=list)
    reference_source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return json_safe({"schema_version": ROBUSTNESS_SCHEMA_VERSION, "kind": "robustness",
                       "suite": self.base.suite, "policy": self.base.label,
                       "base": {**run_info(self.base), **self.base_stats},
                       "perturbed": self.rows, "reference": self.reference,
                       "reference_source": self.reference_source})


def _rate(results: list[EpisodeResult]) -> dict[str, Any]:
    n, k = len(results), sum(bool(e.success) for e in results)
    lo, hi = wilson(k, n) if n else (float("nan"), float("nan"))
    return {"n": n, "successes": k, "rate": k / n if n else None, "ci": [lo, hi], "ci_method": "wilson-95"}


def robustness_row(base: Run, run: Run) -> dict[str, Any]:
    """Success of a perturbed run and its drop from the base run (base − perturbed; > 0: worse under the
    perturbation): paired over the episodes that start from the same state, else unpaired over all."""
    pairs = episode_pairs(base, run)
    row: dict[str, Any] = {"path": str(run.path), "split": run.manifest.split, "label": run.label,
                           "protocol_fingerprint": run.manifest.protocol_fingerprint,
                           "errors": sum(e.error is not None for e in run.results), **_rate(run.results)}
    if pairs:
        st = paired_success(pairs)  # B = perturbed, A = base: diff = p_pert − p_base
        row.update({"pairing": "paired", "episodes_paired": len(pairs),
                    "base_rate_on_pairs": st["a"]["rate"], "rate_on_pairs": st["b"]["rate"],
                    "drop": -st["diff"], "drop_ci": [-st["ci"][1], -st["ci"][0]], "ci_method": "newcombe-paired-95",
                    "p_value": st["p_value"], "test": "mcnemar-exact",
                    "base_only": st["a_only"], "perturbed_only": st["b_only"]})
    else:
        a = _rate(base.results)
        lo, hi = newcombe_unpaired(a["successes"], a["n"], row["successes"], row["n"])
        row.update({"pairing": "unpaired", "episodes_paired": 0,
                    "drop": (a["rate"] - row["rate"]) if a["n"] and row["n"] else None,
                    "drop_ci": [-hi, -lo], "ci_method": "newcombe-unpaired-95",
                    "p_value": fisher_exact(a["successes"], a["n"], row["successes"], row["n"]),
                    "test": "fisher-exact"})
    return row


def _reference_rows(base: Run, splits: list[str]) -> tuple[list[dict[str, Any]], str | None]:
    import pandas as pd

    from vla_bench.report import reference_path

    name = layout_of(base).robustness_reference
    if not name or not reference_path(name).exists():
        return [], None
    df = pd.read_csv(reference_path(name))
    df = df[df["split"].isin(splits)]
    return ([{"method": r.method, "split": r.split, "success": float(r.success), "source": r.source}
             for r in df.itertuples()], name)


def robustness_table(base: Run, perturbed: list[Run], reference: bool = True) -> Robustness:
    """One policy on a base split and its perturbations: base success, each perturbed success and the drop."""
    check_robustness_runs(base, perturbed)
    rows = [robustness_row(base, r) for r in perturbed]
    splits = [base.manifest.split] + [r["split"] for r in rows]
    ref, src = _reference_rows(base, splits) if reference else ([], None)
    stats = {**_rate(base.results), "errors": sum(e.error is not None for e in base.results)}
    return Robustness(base, list(perturbed), stats, rows, ref, src)


def robustness_paths(base: str | Path, perturbed: list[str | Path], reference: bool = True) -> Robustness:
    runs = load_runs([base, *perturbed])
    return robustness_table(runs[0], runs[1:], reference)


def _title(run: Run, split: str | None) -> str:
    return layout_of(run).split_titles.get(split or "", split or "?")


def robustness_rows(r: Robustness) -> list[dict[str, str]]:
    b = r.base_stats
    out = [{"Split": f"{r.base.manifest.split} (base)", "Title": _title(r.base, r.base.manifest.split),
            "N": str(b["n"]), "Success [95% CI]": f"{_pct(b['rate'])} [{_pct(b['ci'][0])}, {_pct(b['ci'][1])}]",
            "Drop (pts)": "–", "Drop 95% CI": "–", "Pairing": "–", "Test": "–"}]
    for x in r.rows:
        pairing = (f"paired ({x['episodes_paired']} episodes)" if x["pairing"] == "paired"
                   else "unpaired (no episode starts from the same state)")
        test = (f"McNemar exact p={_p(x['p_value'])}" if x["test"] == "mcnemar-exact"
                else f"Fisher exact p={_p(x['p_value'])}")
        out.append({"Split": x["split"], "Title": _title(r.base, x["split"]), "N": str(x["n"]),
                    "Success [95% CI]": f"{_pct(x['rate'])} [{_pct(x['ci'][0])}, {_pct(x['ci'][1])}]",
                    "Drop (pts)": _pts(x["drop"]),
                    "Drop 95% CI": f"[{_pts(x['drop_ci'][0])}, {_pts(x['drop_ci'][1])}]"
                                   + (" (Newcombe paired)" if x["pairing"] == "paired" else " (Newcombe)"),
                    "Pairing": pairing, "Test": test})
    return out


def robustness_reference_rows(r: Robustness) -> list[dict[str, str]]:
    """The published success per split (rows) and method (columns)."""
    splits = [r.base.manifest.split] + [x["split"] for x in r.rows]
    methods = list(dict.fromkeys(x["method"] for x in r.reference))
    val = {(x["method"], x["split"]): x["success"] for x in r.reference}
    return [{"Split": s, **{m: (_pct(val[(m, s)]) if (m, s) in val else "–") for m in methods}}
            for s in splits if any((m, s) in val for m in methods)]


def robustness_notes(r: Robustness) -> list[str]:
    out = [f"Policy {r.base.label}; suite {r.base.suite}; base run {r.base.path}. Drop = base − perturbed "
           "success (positive: the perturbation hurts).",
           "Paired: episodes with the same id that start from the same state (same protocol, or the same task "
           "with the same declared init-state digest): Newcombe's paired interval and the exact McNemar test. "
           "Unpaired: all finished episodes of each run, Newcombe's hybrid score interval for independent "
           "proportions and Fisher's exact test. Errored episodes count as failures."]
    errs = {x["split"]: x["errors"] for x in r.rows if x["errors"]}
    if r.base_stats.get("errors") or errs:
        out.append(f"Errored episodes: base {r.base_stats.get('errors', 0)}"
                   + "".join(f", {s} {n}" for s, n in errs.items()) + ".")
    devs = r.base.manifest.deviations
    if devs:
        out.append("All runs deviate from the official protocol in the same way: " + "; ".join(devs))
    if r.reference:
        srcs = sorted({x["source"] for x in r.reference})
        out.append(f"Published rows from {r.reference_source}: " + "; ".join(srcs) + ".")
    return out


def robustness_markdown(r: Robustness) -> str:
    import pandas as pd

    md = dict(index=False, disable_numparse=True)
    parts = [f"### Robustness: {r.base.label} on {r.base.manifest.split} and its perturbations\n",
             pd.DataFrame(robustness_rows(r)).to_markdown(**md), "",
             "\n".join(f"- {n}" for n in robustness_notes(r)), ""]
    ref = robustness_reference_rows(r)
    if ref:
        parts += ["### Published success (reference)\n", pd.DataFrame(ref).to_markdown(**md), ""]
    return "\n".join(parts)


def robustness_json(r: Robustness) -> str:
    return json.dumps(r.to_dict(), indent=2, allow_nan=False)


def write_robustness(r: Robustness, out_dir: Path) -> list[Path]:
    out_dir = output_folder(out_dir, "robustness")
    from vla_bench.fileio import write_outputs

    return write_outputs(out_dir, {"robustness.md": robustness_markdown(r), "robustness.json": robustness_json(r)},
                         "robustness report")


__all__ = ["Comparison", "compare_runs", "compare_paths", "check_comparable", "mcnemar_exact", "newcombe_paired",
           "paired_bootstrap", "paired_t", "to_markdown", "to_json", "to_html", "write", "Robustness",
           "robustness_table", "robustness_paths", "robustness_markdown", "robustness_json", "write_robustness",
           "newcombe_unpaired", "fisher_exact", "episode_pairs"]
