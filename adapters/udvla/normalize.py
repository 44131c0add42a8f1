"""Per-dimension quantile action normalisation (spec 6.4): x = clip(2(a-q01)/(q99-q01+1e-8) - 1, -1, 1).

Statistics come from a pi0-style 5000-bin histogram (quantile = bin edge where the cumulative count
reaches 1% / 99%). The inverse has no epsilon, as in the released code.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vla_bench.types import VlaBenchError

PRESETS = {
    "calvin": ((-0.6996, -0.5776, -0.4336, -0.4232, -0.4652, -1.0, -1.0000000001),
               (0.6764, 0.5560, 0.5944, 0.4264, 0.4120, 0.9996, 0.9996)),
    "libero": ((-0.704625, -0.801, -0.9375, -0.114678, -0.16395, -0.224049, -1.0),
               (0.937125, 0.86775, 0.937125, 0.131753, 0.19275, 0.33535, 0.9996)),
    "bridge": ((-0.028878, -0.041783, -0.026113, -0.081172, -0.093091, -0.207787, 0.0),
               (0.028195, 0.040796, 0.040158, 0.080704, 0.077451, 0.201654, 0.9998)),
}


@dataclass
class ActionNormalizer:
    q01: np.ndarray
    q99: np.ndarray

    def __post_init__(self) -> None:
        self.q01 = np.asarray(self.q01, dtype=np.float64)
        self.q99 = np.asarray(self.q99, dtype=np.float64)
        if self.q01.shape != self.q99.shape or self.q01.ndim != 1:
            raise VlaBenchError("ActionNormalizer: q01 and q99 must be 1-D arrays of the same length")

    @property
    def dim(self) -> int:
        return int(self.q01.shape[0])

    def _check(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if a.shape[-1] != self.dim:
            raise VlaBenchError(f"actions have {a.shape[-1]} dimensions, the normaliser has {self.dim}")
        return a

    def normalize(self, a) -> np.ndarray:
        a = self._check(a)
        return np.clip(2 * (a - self.q01) / (self.q99 - self.q01 + 1e-8) - 1, -1, 1)

    def unnormalize(self, x) -> np.ndarray:
        x = self._check(x)
        return 0.5 * (x + 1) * (self.q99 - self.q01) + self.q01

    @classmethod
    def preset(cls, name: str) -> "ActionNormalizer":
        if name not in PRESETS:
            raise VlaBenchError(f"unknown normaliser preset {name!r}; known: {', '.join(PRESETS)}")
        return cls(*PRESETS[name])

    @classmethod
    def fit(cls, actions, bins: int = 5000) -> "ActionNormalizer":
        """q01/q99 per dimension from (N, D) actions via a histogram, like the pi0 running stats."""
        a = np.asarray(actions, dtype=np.float64).reshape(-1, np.shape(actions)[-1])
        q01, q99 = [], []
        for d in range(a.shape[1]):
            lo, hi = a[:, d].min(), a[:, d].max()
            if hi - lo < 1e-12:
                q01.append(lo); q99.append(hi); continue
            counts, edges = np.histogram(a[:, d], bins=bins, range=(lo, hi))
            cdf = np.cumsum(counts) / counts.sum()
            q01.append(edges[int(np.searchsorted(cdf, 0.01))])
            q99.append(edges[int(np.searchsorted(cdf, 0.99))])
        return cls(np.array(q01), np.array(q99))

    def to_dict(self) -> dict:
        return {"kind": "quantile", "q01": self.q01.tolist(), "q99": self.q99.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ActionNormalizer":
        return cls(d["q01"], d["q99"])

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path) -> "ActionNormalizer":
        return cls.from_dict(json.loads(Path(path).read_text()))
