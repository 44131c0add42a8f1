"""The Policy contract: one policy object serves many concurrent episodes, each through its own ``Session``.

A session holds everything that belongs to one episode (chunk buffers, history frames, RNG, a scripted
expert's plan); the policy object holds the model. ``act_batch(sessions, observations)`` is the entry
point the runner and the policy service call: one forward pass for many episodes. Action chunks are
executed env-side (the runner), so a policy sees an observation only when a new chunk is needed.

Two ways to write a policy:

* ``SessionPolicy``: session-native (``reset(session)``, ``act(session, obs)`` or ``act_batch``), what
  the built-in policies use and what a batched model implements;
* ``BasePolicy``: the simple form, ``reset(episode, action_spec)`` and ``act(obs)`` keeping its episode
  state on ``self`` (the README example; the scripted experts). ``as_policy`` serves it through
  ``PerSession``, which gives each session a shallow copy of the object: the copies share the model, and
  each owns the attributes its ``reset``/``act`` assign (so assign per-episode state in ``reset``; do not
  mutate a container created in ``__init__``). Such a class batches by offering a static
  ``act_many(copies, observations)``: one forward pass over several episodes' copies (UD-VLA does).
"""
from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vla_bench.types import ActionSpec, Configurable, EpisodeSpec, Observation, VlaBenchError, redact, secret_names

_ids = itertools.count()


@dataclass
class Session:
    """One episode inside a policy. ``state`` is the policy's to fill; ``rng`` is seeded from the episode
    (seed, index), so a policy that samples acts the same whichever worker or batch runs the episode."""

    id: str
    episode: EpisodeSpec
    action_spec: ActionSpec
    state: dict[str, Any] = field(default_factory=dict)
    rng: np.random.Generator = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.rng is None:
            self.rng = np.random.default_rng([self.episode.seed & 0xFFFFFFFF, self.episode.index])

    @classmethod
    def start(cls, episode: EpisodeSpec, action_spec: ActionSpec, prefix: str = "") -> "Session":
        return cls(f"{prefix}{episode.episode_id}#{next(_ids)}", episode, action_spec)


@runtime_checkable
class Policy(Protocol):
    """What the runner and the policy service talk to.

    ``reset(session)`` starts an episode and, where the suite's protocol says so (CALVIN), every subtask;
    ``act_batch(sessions, observations)`` returns, per session, one action (dim,) or an action chunk
    (k, dim); ``end(session)`` frees what the session held. ``privileged``: the policy reads
    ``Observation.privileged`` (scripted experts only). ``cameras``: the cameras it needs (None = the suite's
    official ones, () = none). ``image_size``: the square size it wants images resized to by the env (None =
    the suite's own; any other value changes pixels and is recorded as a deviation). ``config()``: what the
    manifest records about it as built; ``close()`` frees the model.
    """

    name: str
    privileged: bool
    cameras: tuple[str, ...] | None
    image_size: int | None

    def reset(self, session: Session) -> None: ...

    def act_batch(self, sessions: list[Session], observations: list[Observation]) -> list[np.ndarray]: ...

    def end(self, session: Session) -> None: ...

    def config(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


class SessionPolicy(Configurable):
    """Base class of session-native policies: override ``reset``/``act`` (per session) or ``act_batch``
    (one forward pass for many sessions). Constructor options are recorded for the manifest."""

    name = "policy"
    privileged = False
    cameras: tuple[str, ...] | None = None
    image_size: int | None = None

    def reset(self, session: Session) -> None:
        pass

    def act(self, session: Session, obs: Observation) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} implements neither act nor act_batch")

    def act_batch(self, sessions: list[Session], observations: list[Observation]) -> list[np.ndarray]:
        return [self.act(s, o) for s, o in zip(sessions, observations)]

    def end(self, session: Session) -> None:
        session.state.clear()

    def config(self) -> dict[str, Any]:
        """What the manifest records about this policy: its constructor options (secrets redacted)."""
        return self.options()

    def close(self) -> None:
        pass


class BasePolicy(Configurable):
    """The simple form: one episode at a time, its state on ``self``. Served per session by ``PerSession``.
    Constructor options are recorded automatically for the manifest."""

    name = "policy"
    privileged = False
    cameras: tuple[str, ...] | None = None
    image_size: int | None = None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        self.episode = episode
        self.action_spec = action_spec

    def act(self, obs: Observation) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        return self.options()

    def close(self) -> None:
        pass


class PerSession(SessionPolicy):
    """Serves a simple policy (``reset(episode, action_spec)``/``act(obs)``, e.g. a ``BasePolicy``) to many
    sessions: each session gets a shallow copy, so per-episode attributes never leak between episodes."""

    def __init__(self, inner: Any):
        self._options = {}
        self.inner = inner
        self.name = getattr(inner, "name", None) or "policy"
        self.privileged = bool(getattr(inner, "privileged", False))
        self.cameras = getattr(inner, "cameras", None)
        self.image_size = getattr(inner, "image_size", None)

    def reset(self, session: Session) -> None:
        clone = session.state.get("policy")
        if clone is None:
            clone = session.state["policy"] = copy.copy(self.inner)
        clone.reset(session.episode, session.action_spec)

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        return session.state["policy"].act(obs)

    def act_batch(self, sessions: list[Session], observations: list[Observation]) -> list[np.ndarray]:
        """One call for many episodes when the class offers it: ``act_many(copies, observations)``, a
        static method that runs one forward pass over several episodes' copies (they share the model)."""
        copies = [s.state["policy"] for s in sessions]
        many = getattr(type(self.inner), "act_many", None)
        if many is not None and len(copies) > 1:
            return list(many(copies, observations))
        return [c.act(o) for c, o in zip(copies, observations)]

    def config(self) -> dict[str, Any]:
        fn = getattr(self.inner, "config", None)
        return redact(dict(fn()), secret_names(self.inner)) if callable(fn) else {}

    def close(self) -> None:
        fn = getattr(self.inner, "close", None)
        if callable(fn):
            fn()


def describe(policy: SessionPolicy, name: str) -> dict[str, Any]:
    """A policy as built: what the manifest records and what a served policy's clients need to know."""
    built = policy.inner if isinstance(policy, PerSession) else policy
    return {"name": name, "class": type(built).__name__, "options": policy.config(),
            "cameras": None if policy.cameras is None else list(policy.cameras),
            "image_size": policy.image_size, "privileged": bool(policy.privileged),
            **({"floor": str(floor)} if (floor := getattr(built, "floor", None)) else {})}


def as_policy(obj: Any, name: str) -> SessionPolicy:
    """``obj`` as a session policy: session-native ones pass through; a simple one (``reset``/``act``) is
    served per session; anything else is refused with what is missing."""
    if isinstance(obj, SessionPolicy):
        return obj
    missing = [m for m in ("reset", "act") if not callable(getattr(obj, m, None))]
    if missing:
        raise VlaBenchError(f"policy {name!r} ({type(obj).__name__}) is not a policy: it has no "
                            f"{' and no '.join(missing)} method (see README: Evaluating your own policy)")
    return PerSession(obj)


def act_one(policy: Policy, session: Session, obs: Observation) -> np.ndarray:
    return policy.act_batch([session], [obs])[0]
