"""Success rates with Wilson intervals, CALVIN chain metrics, per-task breakdowns.

Errored episodes (a crash, a bad action, a timeout after its retry) count as failures and are also
counted separately, so an unstable policy or simulator cannot look better by crashing.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable

from vla_bench.types import EpisodeResult


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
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
