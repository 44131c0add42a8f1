"""Anytime-valid early stopping: `vla-bench eval --stop-when RULE`.

The success rate is watched through a confidence sequence (CS) for a Bernoulli mean: a sequence of intervals
``C_1, C_2, ...`` that contains the true rate at *every* episode count simultaneously with probability ≥ 95%,
so stopping whenever a rule on the interval holds (a data-dependent number of episodes) keeps 95% coverage;
a Wilson interval computed after such a stop does not.

Method: Robbins' beta-binomial mixture martingale (Robbins 1970, "Statistical methods related to the law of the
iterated logarithm"; Howard, Ramdas, McAuliffe & Sekhon 2021, "Time-uniform, nonparametric, nonasymptotic
confidence sequences", Ann. Statist. 49(2), §3 and Prop. 4). For S successes in t episodes and a Beta(a, b)
mixing prior,

    M_t(p) = B(a + S, b + t − S) / B(a, b) / (p^S (1 − p)^(t − S))

is a nonnegative martingale with M_0 = 1 when p is the true rate, so by Ville's inequality
P(∃t: M_t(p) ≥ 1/α) ≤ α, and ``C_t = {p : M_t(p) < 1/α}`` (an interval: log M_t is convex in p) is a
(1 − α) CS. We report the running intersection ``C_1 ∩ ... ∩ C_t`` (also a CS). Prior: Beta(1/2, 1/2).

Rules (``parse_rule``): ``halfwidth<W`` (the interval's half-width is below W), ``above:R`` (its lower end is
above R), ``below:R`` (its upper end is below R), ``decided:R`` (either). The watched quantity is the
episode's ``success`` (CALVIN: the whole chain of 5 subtasks; errored episodes count as failures; episodes lost
to infrastructure are left out, as in the report). Episodes still run in the official order; the rule is
evaluated on the contiguous prefix of finished episodes in that order, at every prefix length, so the stop
does not depend on the number of workers.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from vla_bench.store import Manifest
from vla_bench.types import VlaBenchError

ALPHA = 0.05
PRIOR = (0.5, 0.5)
METHOD = "robbins-beta-binomial-mixture-cs-95"
METHOD_TEXT = ("anytime-valid 95% confidence sequence (Robbins' beta-binomial mixture, Beta(1/2, 1/2), "
               "running intersection)")
RULE_SYNTAX = "halfwidth<W, above:R, below:R or decided:R (W, R in (0, 1))"


def _log_m(p, s, t, a: float = PRIOR[0], b: float = PRIOR[1]):
    """log M_t(p), elementwise."""
    from scipy.special import betaln, xlog1py, xlogy

    return betaln(a + s, b + t - s) - betaln(a, b) - xlogy(s, p) - xlog1py(t - s, -p)


def cs_raw(s, t, alpha: float = ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """The interval ``{p : M_t(p) < 1/alpha}`` for arrays of successes ``s`` out of ``t`` (no intersection)."""
    from scipy.optimize.elementwise import find_root

    s, t = np.broadcast_arrays(np.asarray(s, float), np.asarray(t, float))
    s, t = s.ravel(), t.ravel()
    lo, hi = np.zeros_like(s), np.ones_like(s)
    level = np.log(1 / alpha)
    phat = np.where(t > 0, s / np.maximum(t, 1), 0.5)
    eps = 1e-15

    def f(p, s_, t_):
        return _log_m(p, s_, t_) - level

    for side in ("lo", "hi"):
        need = (s > 0) if side == "lo" else (s < t)
        if not need.any():
            continue
        ss, tt, ph = s[need], t[need], phat[need]
        a, b = (np.full_like(ph, eps), ph) if side == "lo" else (ph, np.full_like(ph, 1 - eps))
        ok = f(a if side == "lo" else b, ss, tt) > 0  # M at the far end of the bracket exceeds the level
        root = np.where(side == "lo", 0.0, 1.0) * np.ones_like(ph)
        if ok.any():
            res = find_root(f, (a[ok], b[ok]), args=(ss[ok], tt[ok]), tolerances={"xatol": 1e-10, "xrtol": 1e-10})
            root[ok] = res.x
        (lo if side == "lo" else hi)[need] = root
    return lo, hi


def cs_path(outcomes: Iterable[bool], alpha: float = ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """The CS (running intersection) after each of a sequence of outcomes: arrays lo[t-1], hi[t-1]."""
    x = np.asarray(list(outcomes), float)
    if not len(x):
        return np.zeros(0), np.zeros(0)
    s = np.cumsum(x)
    t = np.arange(1, len(x) + 1)
    lo, hi = cs_raw(s, t, alpha)
    return np.maximum.accumulate(lo), np.minimum.accumulate(hi)


@dataclass(frozen=True)
class Rule:
    kind: str      # "halfwidth", "above", "below", "decided"
    value: float

    @property
    def text(self) -> str:
        return f"halfwidth<{self.value:g}" if self.kind == "halfwidth" else f"{self.kind}:{self.value:g}"

    def holds(self, lo, hi):
        """Elementwise: does the rule hold for intervals [lo, hi]?"""
        lo, hi = np.asarray(lo), np.asarray(hi)
        if self.kind == "halfwidth":
            return (hi - lo) / 2 < self.value
        if self.kind == "above":
            return lo > self.value
        if self.kind == "below":
            return hi < self.value
        return (lo > self.value) | (hi < self.value)


def parse_rule(text: str) -> Rule:
    raw = text.strip().replace(" ", "")
    m = re.fullmatch(r"(?:halfwidth|hw)<([0-9.eE+-]+)", raw) or re.fullmatch(r"(above|below|decided):([0-9.eE+-]+)", raw)
    if not m:
        raise VlaBenchError(f"--stop-when {text!r}: unknown rule; use {RULE_SYNTAX}")
    kind, val = ("halfwidth", m.group(1)) if m.re.groups == 1 else (m.group(1), m.group(2))
    try:
        v = float(val)
    except ValueError:
        raise VlaBenchError(f"--stop-when {text!r}: {val!r} is not a number; use {RULE_SYNTAX}") from None
    if not 0 < v < 1 or (kind == "halfwidth" and v >= 0.5):
        raise VlaBenchError(f"--stop-when {text!r}: the value must be in (0, 1) (a half-width below 0.5)")
    return Rule(kind, v)


def first_stop(rules: list[Rule], lo: np.ndarray, hi: np.ndarray) -> int | None:
    """The first prefix length t (1-based) at which any rule holds, or None."""
    hit = np.zeros(len(lo), bool)
    for r in rules:
        hit |= r.holds(lo, hi)
    idx = np.flatnonzero(hit)
    return int(idx[0]) + 1 if len(idx) else None


class Monitor:
    """Watches the contiguous prefix (official order) of finished episodes of a session's selection.

    ``add(result)`` records a final result; ``stop_at`` is the prefix length at which a rule first held
    (None while none has). Errored episodes count as failures; ``skip(result)`` says an episode is left out
    of the count (lost to infrastructure), as the report does."""

    def __init__(self, rules: list[Rule], episode_ids: list[str], skip=None):
        self.rules = rules
        self.ids = list(episode_ids)
        self.skip = skip or (lambda r: False)
        self.final: dict[str, Any] = {}
        self.prefix = 0          # episodes of the selection (in order) that are final
        self.outcomes: list[bool] = []  # counted outcomes of that prefix, in order
        self.counted_ids: list[str] = []
        self.lo: list[float] = []
        self.hi: list[float] = []
        self.stop_at: int | None = None  # number of selected episodes covered when the rule held

    def add(self, result) -> bool:
        """Record a final result; True when a rule holds (now or before)."""
        self.final[result.episode_id] = result
        while self.stop_at is None and self.prefix < len(self.ids) and self.ids[self.prefix] in self.final:
            r = self.final[self.ids[self.prefix]]
            self.prefix += 1
            if self.skip(r):
                continue
            self.outcomes.append(bool(r.success))
            self.counted_ids.append(r.episode_id)
            lo, hi = cs_raw([sum(self.outcomes)], [len(self.outcomes)])
            self.lo.append(max(float(lo[0]), self.lo[-1] if self.lo else 0.0))
            self.hi.append(min(float(hi[0]), self.hi[-1] if self.hi else 1.0))
            if first_stop(self.rules, np.array(self.lo[-1:]), np.array(self.hi[-1:])):
                self.stop_at = self.prefix
        return self.stop_at is not None

    def record(self) -> dict[str, Any]:
        """What the manifest keeps (``early_stop``)."""
        n, k = len(self.outcomes), int(sum(self.outcomes))
        rec = {"rules": [r.text for r in self.rules], "method": METHOD, "alpha": ALPHA, "prior": list(PRIOR),
               "stopped": self.stop_at is not None, "selected": len(self.ids), "covered": self.prefix,
               "counted": n, "successes": k,
               "interval": [self.lo[-1], self.hi[-1]] if n else [0.0, 1.0]}
        if self.stop_at is not None:
            rec["episode_ids"] = list(self.counted_ids)
            rec["last_episode"] = self.ids[self.stop_at - 1]
        return rec


def simulate(p: float, rules: list[Rule], runs: int = 2000, max_episodes: int = 2000, seed: int = 0,
             alpha: float = ALPHA) -> dict[str, Any]:
    """Monte Carlo check of the CS under a stopping rule: ``runs`` simulated runs of Bernoulli(p) episodes, each
    stopped at the first prefix where a rule holds (else after ``max_episodes``). Returns the coverage of the
    interval at the stop, the time-uniform coverage (p inside the CS at every t ≤ max_episodes) and the
    stopping times' mean and quartiles."""
    rng = np.random.default_rng(seed)
    x = rng.random((runs, max_episodes)) < p
    s = np.cumsum(x, axis=1)
    t = np.broadcast_to(np.arange(1, max_episodes + 1), s.shape)
    key = s * (max_episodes + 1) + t
    uniq, inv = np.unique(key, return_inverse=True)
    lo_u, hi_u = cs_raw(uniq // (max_episodes + 1), uniq % (max_episodes + 1), alpha)
    lo = np.maximum.accumulate(lo_u[inv].reshape(s.shape), axis=1)
    hi = np.minimum.accumulate(hi_u[inv].reshape(s.shape), axis=1)
    hit = np.zeros(s.shape, bool)
    for r in rules:
        hit |= r.holds(lo, hi)
    stop = np.where(hit.any(axis=1), hit.argmax(axis=1), max_episodes - 1)
    rows = np.arange(runs)
    covered = (lo[rows, stop] <= p) & (p <= hi[rows, stop])
    uniform = ((lo <= p) & (p <= hi)).all(axis=1)
    n = stop + 1
    return {"p": p, "runs": runs, "rules": [r.text for r in rules], "coverage_at_stop": float(covered.mean()),
            "coverage_uniform": float(uniform.mean()), "stopped": float(hit.any(axis=1).mean()),
            "episodes_mean": float(n.mean()), "episodes_quartiles": [float(q) for q in np.percentile(n, [25, 50, 75])]}


DEVIATION_PREFIX = "early stop"


class Stop(Exception):
    """Raised from the runner's result callback when a rule holds: the backend stops dispatching episodes."""


def start(store, rules: Iterable[str], episodes: list, done: dict[str, Any]) -> Monitor | None:
    """The monitor of a session run with ``--stop-when`` (None without), fed the finished episodes."""
    parsed = [parse_rule(r) for r in rules or ()]
    if not parsed:
        return None
    from vla_bench.episode import is_lost

    mon = Monitor(parsed, [e.episode_id for e in episodes], skip=is_lost)
    for e in episodes:
        if e.episode_id in done and mon.add(done[e.episode_id]):
            break
    return mon


def finish(store, monitor: Monitor | None) -> None:
    """Record the session's stop in the manifest (``early_stop``; a deviation when it stopped before the
    selection's end). A session without --stop-when clears an earlier session's record: its episodes count."""
    devs = [d for d in store.manifest.deviations if not d.startswith(DEVIATION_PREFIX)]
    if monitor is None:
        if store.manifest.early_stop is None:
            return
        store.manifest.early_stop = None
    else:
        rec = monitor.record()
        store.manifest.early_stop = rec
        if rec["stopped"] and rec["covered"] < rec["selected"]:
            devs.append(deviation_text(rec))
    store.manifest.deviations = devs
    store._write_manifest()


def deviation_text(rec: dict[str, Any]) -> str:
    return (f"{DEVIATION_PREFIX} (--stop-when {' or '.join(rec['rules'])}): only the first {rec['covered']} of "
            f"{rec['selected']} selected episodes in the official order count (through {rec.get('last_episode')})")


def counted(manifest: Manifest, results: list) -> list:
    """The results a report counts: for a run stopped early, only the episodes of the stopped prefix."""
    rec = manifest.early_stop
    if not isinstance(rec, dict) or not rec.get("stopped") or not isinstance(rec.get("episode_ids"), list):
        return results
    keep = set(rec["episode_ids"])
    return [r for r in results if r.episode_id in keep]


def summary(manifest: Manifest, results: list) -> dict[str, Any] | None:
    """``early_stop`` of a run in report.json: the rule, whether and where it stopped, and the confidence
    sequence over the counted episodes (None for a run not watched by --stop-when)."""
    rec = manifest.early_stop
    if not isinstance(rec, dict):
        return None
    ordered = sorted(counted(manifest, results), key=lambda r: r.index)
    lo, hi = cs_path([bool(r.success) for r in ordered]) if ordered else ([0.0], [1.0])
    return {"rules": rec.get("rules"), "stopped": bool(rec.get("stopped")), "covered": rec.get("covered"),
            "selected": rec.get("selected"), "last_episode": rec.get("last_episode"), "n": len(ordered),
            "successes": sum(bool(r.success) for r in ordered), "lo": float(lo[-1]), "hi": float(hi[-1]),
            "interval": METHOD}


def report_note(manifest: Manifest, results: list, name: str) -> str | None:
    """The line printed under the report's tables for a run watched by --stop-when: the rule, where it
    stopped, and the confidence-sequence interval (recomputed from the counted results)."""
    rec = manifest.early_stop
    if not isinstance(rec, dict):
        return None
    ordered = sorted(counted(manifest, results), key=lambda r: r.index)
    n, k = len(ordered), sum(bool(r.success) for r in ordered)
    if n:
        lo, hi = cs_path([bool(r.success) for r in ordered])
        ci = f"[{100 * lo[-1]:.1f}, {100 * hi[-1]:.1f}]"
    else:
        ci = "[0.0, 100.0]"
    rules = " or ".join(rec.get("rules") or [])
    if rec.get("stopped"):
        head = (f"{name}: stopped early by --stop-when {rules} after {rec.get('covered')} of {rec.get('selected')} "
                f"selected episodes (official order)")
    else:
        head = f"{name}: watched by --stop-when {rules}; the rule did not hold ({rec.get('covered')} episodes)"
    return (f"{head}: success {k}/{n} = {100 * k / n if n else 0:.1f}%, {METHOD_TEXT} {ci}. "
            "The Wilson intervals in the tables assume a number of episodes fixed in advance.")


__all__ = ["Stop", "start", "finish", "cs_raw", "cs_path", "Rule", "parse_rule", "first_stop", "Monitor", "counted", "report_note",
           "deviation_text", "simulate", "summary", "METHOD", "ALPHA"]
