"""`vla-bench plan`: how many episodes are enough?

* ``plan rate``: the episodes needed for a success rate's Wilson 95% interval (``metrics.wilson``, as every
  report prints) to have an expected half-width at most W, for an assumed rate p or a pilot run's rate. The
  expectation is exact: the half-width averaged over the binomial distribution of successes at n. Also printed:
  roughly how many episodes ``eval --stop-when halfwidth<W`` would take (the anytime-valid interval is wider).
* ``plan compare``: the episode pairs needed to detect a paired success difference δ = p_B − p_A with power
  1 − β by the exact McNemar test at level α (``compare.mcnemar_exact``, as ``vla-bench compare`` uses). Pairs
  are discordant with probability ψ (the *discordance*: A and B differ on an episode); given m discordant
  pairs, B wins each with probability (ψ + δ)/(2ψ). The power is exact: the probability of rejection summed
  over the binomial distribution of m. ψ is assumed, measured on two pilot runs of the same episodes, or (when
  only rates are known) that of independent outcomes, p_A(1 − p_B) + p_B(1 − p_A).

The smallest n is found by bisection on the exact expectation / power (the exact test's power saw-tooths in n
by a fraction of a percent; the n printed is the first at which the target is met).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from vla_bench.metrics import wilson
from vla_bench.types import VlaBenchError

MAX_N = 1_000_000


def _check_prob(name: str, v: float, open_: bool = False) -> float:
    if v is None or not (0 < v < 1 if open_ else 0 <= v <= 1) or math.isnan(v):
        raise VlaBenchError(f"{name} must be in {'(0, 1)' if open_ else '[0, 1]'}, got {v}")
    return float(v)


# ------------------------------------------------------------------------------------------ one rate

def expected_halfwidth(p: float, n: int) -> float:
    """E[(hi − lo)/2] of the Wilson 95% interval over K ~ Binomial(n, p)."""
    from scipy.stats import binom

    lo_k, hi_k = (int(x) for x in binom.ppf([1e-12, 1 - 1e-12], n, p))
    ks = np.arange(max(0, lo_k - 1), min(n, hi_k + 1) + 1)
    w = binom.pmf(ks, n, p)
    hw = np.array([(lambda a, b: (b - a) / 2)(*wilson(int(k), n)) for k in ks])
    return float((w * hw).sum() / w.sum())


def _smallest(ok, lo: int = 1, hi: int = MAX_N) -> int:
    """Smallest n in [lo, hi] with ok(n) (assumed monotone up to saw-tooth); error if none."""
    if not ok(hi):
        raise VlaBenchError(f"more than {hi:,} episodes would be needed; relax the target")
    while lo < hi:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid + 1
    return lo


@dataclass
class RatePlan:
    p: float
    halfwidth: float
    episodes: int
    expected_halfwidth: float
    halfwidth_at_p: float
    sequential_episodes: list[float] | None = None
    pilot: dict[str, Any] | None = None
    kind: str = "rate"


def plan_rate(p: float, halfwidth: float, pilot: dict[str, Any] | None = None) -> RatePlan:
    p = _check_prob("the rate p", p)
    if not 0 < halfwidth < 0.5:
        raise VlaBenchError(f"--halfwidth must be in (0, 0.5), got {halfwidth}")
    n = _smallest(lambda m: expected_halfwidth(p, m) <= halfwidth)
    k = round(p * n)
    lo, hi = wilson(k, n)
    return RatePlan(p, halfwidth, n, expected_halfwidth(p, n), (hi - lo) / 2, sequential_n(p, halfwidth, n), pilot)


def sequential_n(p: float, halfwidth: float, fixed_n: int, runs: int = 500) -> list[float] | None:
    """Quartiles of the episodes ``eval --stop-when halfwidth<W`` takes at rate p (the anytime-valid
    interval of ``stopping``, simulated: ``runs`` runs, fixed seed); None if most would not stop within
    6× the fixed-n design."""
    from vla_bench.stopping import Rule, simulate

    sim = simulate(p, [Rule("halfwidth", halfwidth)], runs=runs, max_episodes=min(6 * fixed_n + 100, 40_000))
    return sim["episodes_quartiles"] if sim["stopped"] > 0.75 else None


# ------------------------------------------------------------------------------------------ paired

def mcnemar_critical(m: np.ndarray, alpha: float) -> np.ndarray:
    """Largest c with P(X ≤ c) ≤ α/2 for X ~ Binomial(m, 1/2) (−1 if none): the exact two-sided McNemar test
    (binomial test of the discordant pairs against 1/2) rejects when B wins ≤ c or ≥ m − c of them."""
    from scipy.stats import binom

    m = np.asarray(m)
    c = binom.ppf(alpha / 2, m, 0.5)  # smallest c with cdf ≥ α/2
    c = np.where(binom.cdf(c, m, 0.5) > alpha / 2 * (1 + 1e-9), c - 1, c)
    return np.where(m > 0, c, -1).astype(int)


def mcnemar_power(n: int, p01: float, p10: float, alpha: float = 0.05) -> float:
    """Exact power of the two-sided exact McNemar test at level ``alpha`` with n pairs, where a pair is
    (A fails, B succeeds) with probability p01 and (A succeeds, B fails) with probability p10."""
    from scipy.stats import binom

    psi = p01 + p10
    if psi <= 0:
        return 0.0
    pi = p01 / psi
    lo_m, hi_m = (int(x) for x in binom.ppf([1e-12, 1 - 1e-12], n, psi))
    m = np.arange(max(0, lo_m - 1), min(n, hi_m + 1) + 1)
    c = mcnemar_critical(m, alpha)
    reject = np.where(c >= 0, binom.cdf(c, m, pi) + binom.sf(m - c - 1, m, pi), 0.0)
    w = binom.pmf(m, n, psi)
    return float((w * reject).sum() / w.sum())


@dataclass
class PairedPlan:
    p_a: float | None
    diff: float
    discordance: float
    p01: float
    p10: float
    power: float
    alpha: float
    episodes: int
    achieved_power: float
    discordance_source: str
    pilot: dict[str, Any] | None = None
    kind: str = "compare"
    notes: list[str] = field(default_factory=list)


def plan_paired(diff: float, discordance: float | None = None, p_a: float | None = None, power: float = 0.8,
                alpha: float = 0.05, source: str | None = None, pilot: dict[str, Any] | None = None) -> PairedPlan:
    """Pairs needed to detect ``diff`` = p_B − p_A with the exact McNemar test."""
    power = _check_prob("--power", power, open_=True)
    alpha = _check_prob("--alpha", alpha, open_=True)
    if diff is None or diff == 0 or not -1 < diff < 1:
        raise VlaBenchError(f"--diff (p_B − p_A to detect) must be non-zero and in (-1, 1), got {diff}")
    notes = []
    if discordance is None:
        if p_a is None:
            raise VlaBenchError("plan compare: give --discordance, or --pa (A's rate; the discordance of "
                                "independent outcomes is then assumed), or pilot runs")
        p_b = p_a + diff
        _check_prob("p_A + diff", p_b)
        discordance = p_a * (1 - p_b) + p_b * (1 - p_a)
        source = source or "independent outcomes (p_A(1 − p_B) + p_B(1 − p_A)); paired runs are usually less discordant"
    discordance = _check_prob("--discordance", discordance)
    if discordance < abs(diff):
        raise VlaBenchError(f"the discordance ψ = {discordance:g} must be at least |diff| = {abs(diff):g} (a "
                            "difference needs at least that many episodes on which A and B differ)")
    p01, p10 = (discordance + diff) / 2, (discordance - diff) / 2
    if p_a is not None and (p10 > p_a + 1e-12 or p01 > 1 - p_a + 1e-12):
        raise VlaBenchError(f"inconsistent design: with p_A = {p_a:g}, diff {diff:g} and discordance "
                            f"{discordance:g}, A would succeed-alone on {p10:g} of episodes (≤ p_A) and B on "
                            f"{p01:g} (≤ 1 − p_A)")
    n = _smallest(lambda m: mcnemar_power(m, p01, p10, alpha) >= power)
    return PairedPlan(p_a, diff, discordance, p01, p10, power, alpha, n, mcnemar_power(n, p01, p10, alpha),
                      source or "given", pilot, notes=notes)


# ------------------------------------------------------------------------------------------ pilots

def _counted(run) -> list:
    from vla_bench.episode import is_lost

    return [e for e in run.results if not is_lost(e)]


def pilot_rate(path) -> tuple[float, dict[str, Any]]:
    from vla_bench.report import load_runs

    run = load_runs([path])[0]
    rs = _counted(run)
    if not rs:
        raise VlaBenchError(f"pilot run {path} has no finished episode")
    k = sum(bool(e.success) for e in rs)
    lo, hi = wilson(k, len(rs))
    return k / len(rs), {"path": str(path), "label": run.label, "episodes": len(rs), "successes": k,
                         "rate": k / len(rs), "ci": [lo, hi]}


def pilot_pair(path_a, path_b) -> dict[str, Any]:
    from vla_bench.compare import compare_runs
    from vla_bench.report import load_runs

    a, b = load_runs([path_a, path_b])
    st = compare_runs(a, b).success
    n = st["n"]
    return {"a": str(path_a), "b": str(path_b), "pairs": n, "p_a": st["a"]["rate"], "p_b": st["b"]["rate"],
            "diff": st["diff"], "a_only": st["a_only"], "b_only": st["b_only"],
            "discordance": (st["a_only"] + st["b_only"]) / n, "p_value": st["p_value"], "ci": st["ci"]}


# ------------------------------------------------------------------------------------------ output

def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def to_text(plan) -> str:
    if isinstance(plan, RatePlan):
        lines = []
        if plan.pilot:
            pl = plan.pilot
            lines.append(f"Pilot {pl['path']} ({pl['label']}): {pl['successes']}/{pl['episodes']} = "
                         f"{_pct(pl['rate'])} [{_pct(pl['ci'][0])}, {_pct(pl['ci'][1])}]")
        lines += [f"Rate p = {plan.p:.3f}; target: Wilson 95% interval half-width ≤ {plan.halfwidth:g} "
                  "(expected over the binomial outcome)",
                  f"Episodes needed: {plan.episodes} (expected half-width {plan.expected_halfwidth:.4f}; "
                  f"{plan.halfwidth_at_p:.4f} if the rate comes out at p exactly)"]
        if plan.sequential_episodes:
            q = plan.sequential_episodes
            lines.append(f"With eval --stop-when halfwidth<{plan.halfwidth:g} (anytime-valid interval, wider): "
                         f"median {q[1]:.0f} episodes (quartiles {q[0]:.0f}–{q[2]:.0f}, simulated)")
        return "\n".join(lines)
    lines = []
    if plan.pilot:
        pl = plan.pilot
        lines.append(f"Pilot A {pl['a']} vs B {pl['b']}: {pl['pairs']} pairs, A {_pct(pl['p_a'])}, "
                     f"B {_pct(pl['p_b'])}, diff {100 * pl['diff']:+.1f} pts, discordant {pl['a_only']} (A only) + "
                     f"{pl['b_only']} (B only) = {_pct(pl['discordance'])}, McNemar p={pl['p_value']:.3g}")
    lines += [f"Difference to detect p_B − p_A = {100 * plan.diff:+.1f} pts"
              + (f" (p_A = {plan.p_a:.3f})" if plan.p_a is not None else "")
              + f"; discordance ψ = {plan.discordance:.3f} ({plan.discordance_source})",
              f"Exact McNemar test, two-sided α = {plan.alpha:g}, power ≥ {plan.power:g}",
              f"Episode pairs needed: {plan.episodes} (power {plan.achieved_power:.3f}; each policy evaluated on the "
              f"same {plan.episodes} episodes)"]
    return "\n".join(lines + plan.notes)


def to_json(plan) -> str:
    from vla_bench.report import json_safe

    return json.dumps(json_safe(asdict(plan)), indent=2, allow_nan=False)


def cmd_plan(args) -> int:
    if args.what == "rate":
        if (args.p is None) == (not args.pilot):
            raise VlaBenchError("plan rate: give either --p RATE or --pilot RUN_DIR")
        if args.pilot and len(args.pilot) != 1:
            raise VlaBenchError("plan rate: --pilot takes one run directory")
        pilot = None
        p = args.p
        if args.pilot:
            p, pilot = pilot_rate(args.pilot[0])
        plan = plan_rate(p, args.halfwidth, pilot)
    else:
        pilot, source, diff, psi, p_a = None, None, args.diff, args.discordance, args.pa
        if args.pilot:
            if len(args.pilot) == 2:
                pilot = pilot_pair(*args.pilot)
                p_a = pilot["p_a"] if p_a is None else p_a
                if psi is None:
                    psi = pilot["discordance"]
                    source = f"measured on the pilot pair ({pilot['a_only'] + pilot['b_only']} of {pilot['pairs']})"
                if diff is None:
                    diff = pilot["diff"]
                    if not diff:
                        raise VlaBenchError("plan compare: the pilot runs have the same success rate; give --diff, "
                                            "the difference to detect")
            elif len(args.pilot) == 1:
                p_a, pilot = pilot_rate(args.pilot[0])
            else:
                raise VlaBenchError("plan compare: --pilot takes one run (A's rate) or two (A and B: their "
                                    "discordance)")
        if p_a is None and args.pb is not None and diff is None:
            raise VlaBenchError("plan compare: --pb needs --pa")
        if diff is None and args.pb is not None:
            diff = args.pb - p_a
        if diff is None:
            raise VlaBenchError("plan compare: give --diff (p_B − p_A to detect), --pb, or two pilot runs")
        if psi is not None and psi < abs(diff) and source and source.startswith("measured"):
            raise VlaBenchError(f"plan compare: the pilots' discordance {psi:.3f} is below |diff| {abs(diff):g}; "
                                "give --discordance")
        plan = plan_paired(diff, psi, p_a, args.power, args.alpha, source, pilot)
    print(to_json(plan) if args.format == "json" else to_text(plan))
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("plan", help="how many episodes: a rate's interval width, or the power of a comparison")
    p.add_argument("what", choices=["rate", "compare"],
                   help="rate: episodes for a Wilson half-width; compare: episode pairs to detect a difference")
    p.add_argument("--pilot", nargs="+", metavar="RUN_DIR",
                   help="rate: a run whose success rate is used; compare: runs A and B (their rates and "
                        "discordance), or one run (A's rate)")
    p.add_argument("--p", type=float, help="rate: the assumed success rate")
    p.add_argument("--halfwidth", type=float, default=0.05, help="rate: target half-width (default 0.05)")
    p.add_argument("--pa", type=float, help="compare: A's success rate")
    p.add_argument("--pb", type=float, help="compare: B's success rate (or give --diff)")
    p.add_argument("--diff", type=float, help="compare: the difference p_B − p_A to detect")
    p.add_argument("--discordance", type=float,
                   help="compare: fraction of episodes on which A and B differ (default: measured on two pilots, "
                        "else that of independent outcomes)")
    p.add_argument("--power", type=float, default=0.8, help="compare: power (default 0.8)")
    p.add_argument("--alpha", type=float, default=0.05, help="compare: two-sided level (default 0.05)")
    p.add_argument("--format", choices=["text", "json"], default="text")


__all__ = ["expected_halfwidth", "plan_rate", "sequential_n", "mcnemar_power", "mcnemar_critical", "plan_paired",
           "RatePlan", "PairedPlan", "cmd_plan", "add_parser"]
