"""Success rates with Wilson intervals, CALVIN chain metrics, per-task breakdowns, and the statistical tests
the comparisons use (paired: exact McNemar, Newcombe's paired interval, paired t and bootstrap; unpaired:
Newcombe's hybrid score interval, Fisher's exact test).

Errored episodes (a crash, a bad action, a timeout after its retry) count as failures and are also
counted separately, so an unstable policy or simulator cannot look better by crashing.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from vla_bench.types import EpisodeResult

BOOTSTRAP_SEED = 0
BOOTSTRAP_RESAMPLES = 10_000
Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes out of n (95% by default); (0, 1) when n == 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exact at the ends (the float formula gives 5e-17 for 0 of n, which made error bars negative)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


@dataclass(frozen=True)
class Rate:
    k: int
    n: int

    @property
    def value(self) -> float:
        return self.k / self.n if self.n else float("nan")

    @property
    def ci(self) -> tuple[float, float]:
        return wilson(self.k, self.n)

    def to_dict(self) -> dict:
        lo, hi = self.ci
        return {"k": self.k, "n": self.n, "rate": self.value, "ci95": [lo, hi]}

    def fmt(self, pct: bool = False, digits: int = 3, ci: bool = True) -> str:
        if not self.n:
            return "–"
        lo, hi = self.ci
        if pct:
            s = f"{100 * self.value:.1f}%"
            return s + (f" [{100 * lo:.1f}, {100 * hi:.1f}]" if ci else "")
        s = f"{self.value:.{digits}f}"
        return s + (f" [{lo:.{digits}f}, {hi:.{digits}f}]" if ci else "")


def success_rate(results: Iterable[EpisodeResult]) -> Rate:
    rs = list(results)
    return Rate(sum(bool(r.success) for r in rs), len(rs))


def per_task(results: Iterable[EpisodeResult]) -> dict[str, Rate]:
    groups: dict[str, list[EpisodeResult]] = defaultdict(list)
    for r in results:
        groups[r.task].append(r)
    return {t: success_rate(rs) for t, rs in groups.items()}


def flag_rate(results: Iterable[EpisodeResult], key: str) -> Rate | None:
    """Rate of a boolean per-episode metric (e.g. SimplerEnv's ``grasped``); None if no episode has it."""
    rs = [r for r in results if key in r.metrics]
    if not rs:
        return None
    return Rate(sum(bool(r.metrics[key]) for r in rs), len(rs))


@dataclass
class ChainMetrics:
    """CALVIN: success rate for 1..L subtasks in a row, average length, per-subtask success."""

    n: int
    in_a_row: list[Rate]
    avg_len: float
    avg_len_ci: tuple[float, float]
    per_subtask: dict[str, Rate]
    errors: int

    def to_dict(self) -> dict:
        return {"n": self.n, "in_a_row": [r.to_dict() for r in self.in_a_row], "avg_len": self.avg_len,
                "avg_len_ci95": list(self.avg_len_ci), "errors": self.errors,
                "per_subtask": {k: v.to_dict() for k, v in sorted(self.per_subtask.items())}}


def chain_metrics(results: Iterable[EpisodeResult], chain_len: int = 5,
                  chains: dict[str, tuple[str, ...]] | None = None) -> ChainMetrics:
    """``chains`` maps episode id -> its subtask names, used to attribute failures to the failing subtask
    when a result carries no per-subtask records (e.g. a crashed episode)."""
    rs = list(results)
    n = len(rs)
    lengths = [min(int(r.subtasks_completed), chain_len) for r in rs]
    in_a_row = [Rate(sum(length >= i for length in lengths), n) for i in range(1, chain_len + 1)]
    avg = sum(lengths) / n if n else float("nan")
    if n > 1:
        sd = math.sqrt(sum((x - avg) ** 2 for x in lengths) / (n - 1))
        half = 1.959963984540054 * sd / math.sqrt(n)
        ci = (max(0.0, avg - half), min(float(chain_len), avg + half))
    else:
        ci = (0.0, float(chain_len))
    succ: dict[str, int] = defaultdict(int)
    tried: dict[str, int] = defaultdict(int)
    for r, length in zip(rs, lengths):
        names = [s.name for s in r.subtasks] if r.subtasks else list((chains or {}).get(r.episode_id, ()))
        for i, name in enumerate(names[: length + 1]):
            tried[name] += 1
            if i < length:
                succ[name] += 1
    per = {name: Rate(succ[name], tried[name]) for name in tried}
    return ChainMetrics(n, in_a_row, avg, ci, per, sum(r.error is not None for r in rs))


__all__ = ["wilson", "Rate", "success_rate", "per_task", "flag_rate", "chain_metrics", "ChainMetrics"]


# ------------------------------------------------------------------ tests of two rates

def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value: binomial test of ``b_only`` of the discordant pairs against 1/2."""
    from scipy.stats import binomtest

    n = a_only + b_only
    return 1.0 if n == 0 else float(binomtest(b_only, n, 0.5).pvalue)


def newcombe_paired(both: int, a_only: int, b_only: int, neither: int, z: float = Z95) -> tuple[float, float]:
    """95% interval for p_B − p_A from paired binary outcomes (Newcombe 1998, method 10, as worked in
    Altman et al., *Statistics with confidence*, 2000: the Wilson score limits of each proportion combined
    with the phi correlation of the pairs)."""
    n = both + a_only + b_only + neither
    if n == 0:
        return -1.0, 1.0
    pa, pb = (both + a_only) / n, (both + b_only) / n
    la, ua = wilson(both + a_only, n, z)
    lb, ub = wilson(both + b_only, n, z)
    # rows: B success/fail; columns: A success/fail
    r1, r2, c1, c2 = both + b_only, a_only + neither, both + a_only, b_only + neither
    denom = r1 * r2 * c1 * c2
    # phi of the pairs, with Newcombe's continuity adjustment of ad − bc (0 when it is within n/2 above 0)
    adbc = both * neither - a_only * b_only
    adj = adbc - n / 2 if adbc > n / 2 else (adbc if adbc < 0 else 0.0)
    phi = adj / math.sqrt(denom) if denom else 0.0
    d = pb - pa
    lower = math.sqrt(max(0.0, (pb - lb) ** 2 - 2 * phi * (pb - lb) * (ua - pa) + (ua - pa) ** 2))
    upper = math.sqrt(max(0.0, (ub - pb) ** 2 - 2 * phi * (ub - pb) * (pa - la) + (pa - la) ** 2))
    return max(-1.0, d - lower), min(1.0, d + upper)


def paired_bootstrap(x: np.ndarray, y: np.ndarray, seed: int = BOOTSTRAP_SEED,
                     resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float]:
    """Percentile 95% interval of mean(y − x), resampling pairs with replacement (deterministic)."""
    d = np.asarray(y, float) - np.asarray(x, float)
    n = len(d)
    if n == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    step = max(1, 2_000_000 // n)  # bounded memory: at most ~2M indices at once
    for s in range(0, resamples, step):
        k = min(step, resamples - s)
        means[s:s + k] = d[rng.integers(0, n, size=(k, n))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def paired_t(x: np.ndarray, y: np.ndarray) -> tuple[float, tuple[float, float], float]:
    """Mean of y − x, its paired t 95% interval and two-sided p-value."""
    from scipy import stats

    d = np.asarray(y, float) - np.asarray(x, float)
    n = len(d)
    mean = float(d.mean()) if n else float("nan")
    if n < 2:
        return mean, (float("nan"), float("nan")), float("nan")
    sd = float(d.std(ddof=1))
    if sd == 0:
        return mean, (mean, mean), 1.0 if mean == 0 else 0.0
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    p = float(2 * stats.t.sf(abs(mean) / (sd / math.sqrt(n)), n - 1))
    return mean, (mean - half, mean + half), p


def newcombe_unpaired(ka: int, na: int, kb: int, nb: int, z: float = Z95) -> tuple[float, float]:
    """95% interval for p_B − p_A from two independent samples (Newcombe 1998, hybrid score method 10:
    the Wilson limits of each proportion combined in quadrature)."""
    if not na or not nb:
        return -1.0, 1.0
    pa, pb = ka / na, kb / nb
    la, ua = wilson(ka, na, z)
    lb, ub = wilson(kb, nb, z)
    d = pb - pa
    lower = math.sqrt((pb - lb) ** 2 + (ua - pa) ** 2)
    upper = math.sqrt((ub - pb) ** 2 + (pa - la) ** 2)
    return max(-1.0, d - lower), min(1.0, d + upper)


def fisher_exact(ka: int, na: int, kb: int, nb: int) -> float:
    """Two-sided Fisher exact test of two independent success counts."""
    from scipy.stats import fisher_exact as fe

    if not na or not nb:
        return 1.0
    return float(fe([[ka, na - ka], [kb, nb - kb]]).pvalue)
