"""The Policy contract and a small base class with the defaults most adapters want."""
from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vla_bench.types import ActionSpec, EpisodeSpec, Observation


@runtime_checkable
class Policy(Protocol):
    """``reset`` is called at the start of every episode and, where the suite's protocol says so
    (CALVIN), at the start of every subtask. ``act`` returns one action (dim,) or an action chunk (k, dim)
    that the runner executes open-loop, step by step, until it runs out or the subtask changes.

    ``privileged``: the policy reads ``Observation.privileged`` (scripted experts only).
    ``cameras``: the cameras it needs (None = the suite's official ones, () = none).
    """

    name: str
    privileged: bool
    cameras: tuple[str, ...] | None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...


class BasePolicy:
    """Defaults: official cameras, no privileged state, a sequential ``act_batch`` and a config dict."""

    name = "policy"
    privileged = False
    cameras: tuple[str, ...] | None = None
    image_size: int | None = None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        self.episode = episode
        self.action_spec = action_spec

    def act(self, obs: Observation) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def act_batch(self, observations: list[Observation]) -> list[np.ndarray]:
        """Batched form for runners that step several envs; override to run one forward pass."""
        return [self.act(o) for o in observations]

    def config(self) -> dict[str, Any]:
        """What the manifest records about this policy (constructor options)."""
        cfg = getattr(self, "cfg", None)
        if dataclasses.is_dataclass(cfg):
            return dataclasses.asdict(cfg)
        return dict(getattr(self, "_options", {}))

    def close(self) -> None:
        pass


def policy_config(policy: Any) -> dict[str, Any]:
    fn = getattr(policy, "config", None)
    return fn() if callable(fn) else {}
