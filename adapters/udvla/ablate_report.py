"""`vla-bench ablate`'s reports: one per ablation (``OUT/<ablation>.md`` / ``.json``) from the finished cells,
with Wilson intervals, paired tests against the paper's choice, calls/s and the paper's numbers beside them."""
from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

from vla_bench.types import VlaBenchError
from vla_bench.adapters.udvla.ablate_config import (
    ABLATIONS, BASELINES, DECODINGS, DEFAULT_VARIANTS, MODELS, PAIRED_AGAINST, PAPER_AVG_LEN, PAPER_CHOICE,
    REFERENCE_FILES, REPO_ROOT, AblateConfig, Cell,
)


# ---------------------------------------------------------------------------------------------- reports


def reference_rows(ablation: str) -> dict[str, dict[str, str]]:
    """The paper's rows of one ablation table, by the paper's row name."""
    if ablation not in REFERENCE_FILES and ablation != "decoding":
        return {}
    if ablation == "decoding":
        from vla_bench.report import reference_path

        path = reference_path("decoding.csv")
    else:
        path = REPO_ROOT / "results" / "reference" / REFERENCE_FILES[ablation]
    if not Path(path).exists():
        return {k: {"method": k, "avg_len": str(v)} for k, v in PAPER_AVG_LEN.get(ablation, {}).items()}
    with open(path, newline="") as fh:
        return {r["method"]: r for r in csv.DictReader(fh)}


def _built(run) -> dict[str, Any]:
    built = run.manifest.policy_built or {}
    return (built.get("options") or {}).get("resolved") or {}


def ablation_report(cfg: AblateConfig, ablation: str, out: Path) -> dict[str, Any]:
    from vla_bench.compare import compare_runs
    from vla_bench.metrics import success_rate
    from vla_bench.report import load_runs

    refs = reference_rows(ablation)
    variants = cfg.ablations[ablation]
    choice = PAPER_CHOICE[ablation]
    rows, pairs = [], []
    shared: dict[tuple[str, str], list] = {}        # (A, B) -> each seed's paired episodes
    pooled_runs: dict[str, list] = {}               # variant -> each seed's results
    deviations: dict[str, None] = {}                # every deviation the runs record, once, in order
    for seed in cfg.seeds:
        runs = {}
        for v in variants:
            row, run = _variant_row(cfg, ablation, v, seed, out, refs)
            if run is not None:
                runs[v] = run
                deviations.update(dict.fromkeys(run.manifest.deviations))
            rows.append(row)
        for bname in cfg.baselines:
            run_dir = out / "runs" / f"{bname}-s{seed}"
            row = {"ablation": ablation, "variant": f"baseline:{bname}", "seed": seed, "model": None,
                   "decoder": None, "policy": BASELINES[bname][0], "run": str(run_dir), "baseline": True}
            if (run_dir / "manifest.json").exists() and (run_dir / "episodes.jsonl").exists():
                brun = load_runs([run_dir])[0]
                deviations.update(dict.fromkeys(brun.manifest.deviations))
                r = success_rate(brun.results)
                row.update({"n": r.n, "successes": r.k, "rate": r.value if r.n else None, "ci95": list(r.ci),
                            "errors": sum(e.error is not None for e in brun.results)})
                for v in [v for v in variants if v in runs]:
                    try:
                        c = compare_runs(brun, runs[v])
                    except VlaBenchError as exc:
                        pairs.append({"seed": seed, "a": row["variant"], "b": v, "error": str(exc)})
                        continue
                    pairs.append({"seed": seed, "a": row["variant"], "b": v, **_pair(c.success)})
                    shared.setdefault((row["variant"], v), []).append(c.shared)
            else:
                row.update({"n": 0, "successes": 0, "rate": None, "ci95": None, "pending": True})
            rows.append(row)
        names = [v for v in variants if v in runs]
        ref_arm = PAIRED_AGAINST.get(ablation)
        for i, va in enumerate(names):
            for vb in names[i + 1:]:
                if ref_arm is not None:  # only against the reference, which is A
                    if ref_arm not in (va, vb):
                        continue
                    a, b = (va, vb) if va == ref_arm else (vb, va)
                else:
                    a, b = (va, vb) if vb == choice or va != choice else (vb, va)  # B = the paper's choice
                try:
                    c = compare_runs(runs[a], runs[b])
                except VlaBenchError as exc:
                    pairs.append({"seed": seed, "a": a, "b": b, "error": str(exc)})
                    continue
                pairs.append({"seed": seed, "a": a, "b": b, **_pair(c.success)})
                shared.setdefault((a, b), []).append(c.shared)
        for v, run in runs.items():
            pooled_runs.setdefault(v, []).append(run.results)
    pooled = _pooled(cfg, variants, pooled_runs, shared)
    return {"ablation": ablation, "paper_choice": choice, "variants": variants, "seeds": cfg.seeds, "rows": rows,
            "deviations": list(deviations),
            "paired": pairs, "pooled": pooled,
            "config": {"dataset": cfg.dataset, "train_config": cfg.train_config, "train": cfg.train,
                       "eval": dataclasses.asdict(cfg.eval), "speed_calls": cfg.speed_calls, "threads": cfg.threads},
            "paper_ordering_worst_to_best": [v for v in DEFAULT_VARIANTS[ablation] if v in variants]}


def _variant_row(cfg: AblateConfig, ablation: str, v: str, seed: int, out: Path, refs: dict) -> tuple[dict, Any]:
    """One variant's row for one seed (model, decoding settings, speed, L1, success) and its run (None: pending)."""
    from vla_bench.metrics import success_rate
    from vla_bench.report import load_runs

    model, dec, paper_name = ABLATIONS[ablation][v]
    cell = Cell(model, dec, seed)
    run_dir = out / "runs" / cell.run_name
    row: dict[str, Any] = {"ablation": ablation, "variant": v, "seed": seed, "model": model, "decoder": dec,
                           "train": MODELS[model], "run": str(run_dir), "paper_row": paper_name or None}
    ref = refs.get(paper_name) if paper_name else None
    if ref:
        row["paper_avg_len"] = float(ref["avg_len"])
        if "tokens_per_s" in ref:
            row["paper_tokens_per_s"] = float(ref["tokens_per_s"])
            row["paper_speedup"] = float(ref["speedup"])
    models = Path(cfg.models_dir) if cfg.models_dir else out / "models"
    mj = models / cell.model_dir_name / "udvla.json"
    if mj.exists():
        tc = json.loads(mj.read_text())["policy"]["train_config"]
        row["trained_mask"] = tc.get("mask_rule")
        row["trained_visual_cot"] = tc.get("visual_cot", True)
        row["future_offset"] = tc.get("future_offset")
        row["trained_steps"] = json.loads(mj.read_text())["policy"].get("trained_steps")
    ts = models / cell.model_dir_name / "train_summary.json"
    if ts.exists():
        s = json.loads(ts.read_text())
        row["loss_last50"] = s.get("loss_last50")
        row["sequence_tokens"] = s.get("sequence_tokens")
        row["gen_window"] = s.get("gen_window")
    sp = out / "speed" / f"{cell.run_name}.json"
    if sp.exists():
        row["speed"] = json.loads(sp.read_text())
    l1 = out / "l1" / f"{cell.run_name}.json"
    if l1.exists():
        row["l1"] = json.loads(l1.read_text())
    if (run_dir / "manifest.json").exists() and (run_dir / "episodes.jsonl").exists():
        run = load_runs([run_dir])[0]
        r = success_rate(run.results)
        row.update({"n": r.n, "successes": r.k, "rate": r.value if r.n else None, "ci95": list(r.ci),
                    "errors": sum(e.error is not None for e in run.results)})
        b = _built(run)
        kind = DECODINGS[dec][0]
        row["decode_mask"] = "causal" if kind in ("ar", "jacobi") else b.get("mask")
        row["decode_visual_cot"] = b.get("visual_cot")
        row["decode_steps"] = b.get("steps") if kind == "jd3p" else (b.get("id_steps") if kind == "id"
                                                                       else None)
        row["decoding"] = b.get("decoding")  # temperature, schedule, confidence, after_eoa (None: older run)
    else:
        run = None
        row.update({"n": 0, "successes": 0, "rate": None, "ci95": None, "pending": True})
    return row, run


def _pooled(cfg: AblateConfig, variants: list[str], results: dict[str, list], shared: dict) -> dict[str, Any] | None:
    """With several seeds: each variant's episodes of every seed together (n = seeds x episodes), and each pair
    compared over (seed, episode) pairs. Only variants (and pairs) finished in every seed are pooled."""
    from vla_bench.compare import paired_success
    from vla_bench.metrics import success_rate

    k = len(cfg.seeds)
    if k < 2:
        return None
    rows = []
    for v in variants:
        if len(results.get(v, [])) == k:
            r = success_rate([e for res in results[v] for e in res])
            rows.append({"variant": v, "n": r.n, "successes": r.k, "rate": r.value if r.n else None,
                         "ci95": list(r.ci)})
    pairs = [{"a": a, "b": b, **_pair(paired_success([p for seed_pairs in per_seed for p in seed_pairs]))}
             for (a, b), per_seed in shared.items() if len(per_seed) == k]
    return {"seeds": cfg.seeds, "rows": rows, "paired": pairs}


def _pair(s: dict[str, Any]) -> dict[str, Any]:
    return {"n": s["n"], "a_rate": s["a"]["rate"], "b_rate": s["b"]["rate"], "diff": s["diff"], "ci95": s["ci"],
            "both": s["both"], "a_only": s["a_only"], "b_only": s["b_only"], "neither": s["neither"],
            "p_value": s["p_value"], "test": s["test"], "ci_method": s["ci_method"]}


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}%"


def _ci(ci) -> str:
    return "–" if not ci else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


TITLES = {"attention": "Attention mask (paper Table 5)", "visual_cot": "Visual chain of thought (paper Table 6)",
          "decoding": "Decoding (paper Table 7)",
          "decoding_matched": "Decoding under matched settings (one model, each decoder paired with greedy AR)"}
NOTES = {"attention": "`released` is the release's block mask (`build_blockwise_attn_mask`: current views, future "
                      "views and actions one bidirectional block), with which the paper's 4.64 was measured; "
                      "`hybrid` is the mask its text describes (`token_level`).",
         "decoding_matched": "All on the causal model: only the decoding settings differ. B - A > 0: the arm beats "
                             "greedy AR."}


def settings(r: dict[str, Any]) -> str:
    """A decoder row's settings: temperature, and for JD3P / ID the schedule, confidence, EOA rule and steps."""
    d = r.get("decoding") or {}
    if not d:
        return "–"
    t = f"t={d['temperature']:g}"
    if d.get("schedule") is None:  # AR, Jacobi: left to right, stop at EOA
        return f"{t}, left to right"
    steps = r.get("decode_steps")
    steps = "+".join(str(x) for x in steps) if isinstance(steps, (list, tuple)) else steps
    return f"{t}, {d['schedule']}, conf {d['confidence']}, EOA {d['after_eoa']}, {steps} steps"


def call_stats(sp: dict[str, Any]) -> tuple[str, str]:
    """From the timed calls' decoding stats: the most tokens one step committed, and the mean step at which EOA
    was committed with the mean number of tokens committed after it (discarded), as "step (after)"."""
    calls = [c for c in sp.get("per_call") or [] if c.get("committed_per_step") is not None]
    if not calls:
        return "–", "–"
    most = max(max(c["committed_per_step"], default=0) for c in calls)
    eoa = [c["eoa_step"] for c in calls if c.get("eoa_step") is not None]
    after = sum(c.get("after_eoa_commits") or 0 for c in calls) / len(calls)
    return str(most), (f"{sum(eoa) / len(eoa):.1f} ({after:.1f})" if eoa else f"none ({after:.1f})")


def report_markdown(rep: dict[str, Any]) -> str:
    a = rep["ablation"]
    ev = rep["config"]["eval"]
    lines = [f"### {TITLES[a]}", "",
             f"{ev['suite']} {ev.get('split') or ''}, suite options {ev.get('suite_options', ev.get('suite_args')) or {}}, "
             f"{ev.get('episodes_per_task') or '-'} episodes per task of "
             f"{', '.join(ev.get('tasks') or ['all tasks'])}; JD3P {ev['steps']} steps. Success: the episode's "
             "success (with chain_length=1: the first subtask), Wilson 95% interval. Paper: CALVIN ABCD->D avg. "
             "len. (8B model), not comparable in scale, only in ordering."]
    lines += [NOTES[a]] if a in NOTES else []
    if any(r.get("l1") for r in rep["rows"]):
        l1 = next(r["l1"] for r in rep["rows"] if r.get("l1"))
        lines.append(f"Action L1: normalised, arm dimensions, on the same {l1['frames']} frames of "
                     f"{'held-out episodes' if l1['held_out'] else 'the training recording'} ({l1['data']}) for "
                     f"every decoder; the training data's mean chunk scores {l1['mean_chunk_l1']:.3f} there.")
    lines.append("")
    head = ["variant", "seed", "model (trained mask, visual CoT)", "decoder (decode mask)", "settings", "success",
            "95% CI", "n", "calls/s", "forwards/call", "max tokens/step", "EOA step (after)", "FAST valid",
            "action L1", "paper avg. len."]
    if a == "decoding":
        head.append("paper tokens/s")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rep["rows"]:
        sp = r.get("speed") or {}
        if r.get("baseline"):
            cells = [r["variant"], str(r["seed"]), f"`{r['policy'].split(':')[-1]}` (floor)", "–", "–",
                     "pending" if r.get("pending") else f"{_pct(r['rate'])} ({r['successes']}/{r['n']})",
                     _ci(r.get("ci95")), str(r["n"]), "–", "–", "–", "–", "–", "–", "–"]
            cells += ["–"] if a == "decoding" else []
            lines.append("| " + " | ".join(cells) + " |")
            continue
        model = f"{r['model']} ({r.get('trained_mask', '?')}, {'yes' if r.get('trained_visual_cot', True) else 'no'}"
        if r.get("future_offset") is not None and r.get("trained_visual_cot", True):
            model += f", +{r['future_offset']}"
        model += ")"
        cells = [r["variant"], str(r["seed"]), model, f"{r['decoder']} ({r.get('decode_mask', '?')})", settings(r),
                 "pending" if r.get("pending") else f"{_pct(r['rate'])} ({r['successes']}/{r['n']})",
                 _ci(r.get("ci95")), str(r["n"]),
                 f"{sp['calls_per_s']:.2f}" if sp.get("calls_per_s") else "–",
                 f"{sp['forwards_per_call']:.1f}" if sp.get("forwards_per_call") else "–",
                 *call_stats(sp),
                 f"{sp['fast_decodes'] - sp['fast_fallbacks']}/{sp['fast_decodes']}" if sp.get("fast_decodes") else "–",
                 f"{r['l1']['action_l1']:.3f}" if r.get("l1") else "–",
                 f"{r['paper_avg_len']:.2f}" if r.get("paper_avg_len") is not None else "–"]
        if a == "decoding":
            cells.append(f"{r['paper_tokens_per_s']:.1f}" if r.get("paper_tokens_per_s") is not None else "–")
        lines.append("| " + " | ".join(cells) + " |")
    if rep.get("deviations"):
        lines += ["", "Deviations from the official protocol, as the runs record them:", ""]
        lines += [f"- {d}" for d in rep["deviations"]]
    if rep["paired"]:
        lines += ["", "Paired on identical episodes (`vla_bench.compare`; B - A, Newcombe 95% interval, exact McNemar "
                  "p):", "", "| seed | A | B | n | A only | B only | B - A | 95% CI | p |", "|---|---|---|---|---|---|---|---|---|"]
        for p in rep["paired"]:
            if "error" in p:
                lines.append(f"| {p['seed']} | {p['a']} | {p['b']} | – | – | – | – | – | {p['error'][:60]} |")
                continue
            lines.append(f"| {p['seed']} | {p['a']} | {p['b']} | {p['n']} | {p['a_only']} | {p['b_only']} | "
                         f"{100 * p['diff']:+.1f} pts | {_ci(p['ci95'])} | {p['p_value']:.3f} |")
    pooled = rep.get("pooled")
    if pooled and pooled["rows"]:
        seeds = ", ".join(str(x) for x in pooled["seeds"])
        lines += ["", f"Seeds {seeds} pooled (each seed's episodes together; pairs over (seed, episode)):", "",
                  "| variant | success | 95% CI | n |", "|---|---|---|---|"]
        lines += [f"| {r['variant']} | {_pct(r['rate'])} ({r['successes']}/{r['n']}) | {_ci(r['ci95'])} | {r['n']} |"
                  for r in pooled["rows"]]
        if pooled["paired"]:
            lines += ["", "| A | B | n | A only | B only | B - A | 95% CI | p |", "|---|---|---|---|---|---|---|---|"]
            lines += [f"| {p['a']} | {p['b']} | {p['n']} | {p['a_only']} | {p['b_only']} | {100 * p['diff']:+.1f} pts "
                      f"| {_ci(p['ci95'])} | {p['p_value']:.3f} |" for p in pooled["paired"]]
    return "\n".join(lines) + "\n"
