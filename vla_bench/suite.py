"""The Suite and episode-env contracts (typing.Protocol: suites need not inherit from anything)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vla_bench.types import ActionSpec, EpisodeSpec, EvalProtocol, Observation, StepResult


@dataclass(frozen=True)
class EnvConfig:
    """How the runner wants an env built. ``cameras=None`` means the suite's official cameras;
    ``()`` means render nothing (state-only, e.g. for a privileged expert without video)."""

    cameras: tuple[str, ...] | None = None
    image_size: int | None = None
    depth: bool = False
    privileged: bool = False


@runtime_checkable
class EpisodeEnv(Protocol):
    """One simulator instance, reused across episodes (a worker builds one and resets it per episode).

    ``reset(episode)`` puts the simulator in the episode's initial state and returns the first observation;
    ``step(action)`` executes ONE action of ``action_spec.dim`` values. For chains (CALVIN) the env runs the
    subtask sequence itself: it checks the current subtask's success after every step, moves to the next
    subtask (``StepResult.subtask_changed``) and ends the episode at the first subtask that runs out of steps.
    """

    action_spec: ActionSpec

    def reset(self, episode: EpisodeSpec) -> Observation: ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def close(self) -> None: ...


@runtime_checkable
class Suite(Protocol):
    """A benchmark: its splits, its official episode lists and protocol, and a factory for its env.

    Listing episodes and protocols must not import the simulator (so `vla-bench list` and reports work
    without it); only ``make_env`` does.
    """

    name: str
    default_split: str

    def splits(self) -> list[str]: ...

    def tasks(self, split: str) -> list[str]: ...

    def episodes(self, split: str) -> list[EpisodeSpec]: ...

    def protocol(self, split: str) -> EvalProtocol: ...

    def make_env(self, config: EnvConfig) -> EpisodeEnv: ...

    def options(self) -> dict[str, Any]: ...


def check_split(suite: Suite, split: str | None) -> str:
    from vla_bench.types import VlaBenchError

    split = split or suite.default_split
    if split not in suite.splits():
        raise VlaBenchError(
            f"unknown split {split!r} for suite {suite.name!r}; choose one of: {', '.join(suite.splits())}"
        )
    return split
