"""The Policy contract and a small base class with the defaults most adapters want."""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from vla_bench.types import ActionSpec, Configurable, EpisodeSpec, Observation, VlaBenchError, redact


@runtime_checkable
class Policy(Protocol):
    """``reset`` is called at the start of every episode and, where the suite's protocol says so
    (CALVIN), at the start of every subtask. ``act`` returns one action (dim,) or an action chunk (k, dim)
    that the runner executes open-loop, step by step, until it runs out or the subtask changes.

    ``privileged``: the policy reads ``Observation.privileged`` (scripted experts only).
    ``cameras``: the cameras it needs (None = the suite's official ones, () = none).
    ``image_size``: the square size it wants images resized to by the env (None = the suite's own; any
    other value changes pixels and is recorded as a deviation).
    ``config()``: what the manifest records about it as built; ``close()`` frees its resources.
    """

    name: str
    privileged: bool
    cameras: tuple[str, ...] | None
    image_size: int | None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...

    def act_batch(self, observations: list[Observation]) -> list[np.ndarray]: ...

    def config(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class BasePolicy(Configurable):
    """Defaults: official cameras, no privileged state, a sequential ``act_batch``; the constructor's
    options are recorded automatically for the manifest."""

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
        """What the manifest records about this policy: its constructor options (secrets redacted)."""
        return self.options()

    def close(self) -> None:
        pass


class _Adapted(BasePolicy):
    """Wraps a duck-typed object that has ``reset``/``act`` but not the optional members."""

    def __init__(self, inner: Any):
        self._options = {}
        self.inner = inner
        for attr in ("name", "privileged", "cameras", "image_size"):
            if hasattr(inner, attr):
                setattr(self, attr, getattr(inner, attr))

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        self.inner.reset(episode, action_spec)

    def act(self, obs: Observation) -> np.ndarray:
        return self.inner.act(obs)

    def act_batch(self, observations: list[Observation]) -> list[np.ndarray]:
        fn = getattr(self.inner, "act_batch", None)
        return fn(observations) if callable(fn) else [self.inner.act(o) for o in observations]

    def config(self) -> dict[str, Any]:
        fn = getattr(self.inner, "config", None)
        return redact(dict(fn())) if callable(fn) else {}

    def close(self) -> None:
        fn = getattr(self.inner, "close", None)
        if callable(fn):
            fn()


def as_policy(obj: Any, name: str) -> Policy:
    """``obj`` as a full Policy: an object with every member passes through; one with just ``reset`` and
    ``act`` gets the defaults; anything else is refused with what is missing."""
    missing = [m for m in ("reset", "act") if not callable(getattr(obj, m, None))]
    if missing:
        raise VlaBenchError(f"policy {name!r} ({type(obj).__name__}) is not a policy: it has no "
                            f"{' and no '.join(missing)} method (see README: Evaluating your own policy)")
    if isinstance(obj, Policy):
        return obj
    return _Adapted(obj)
