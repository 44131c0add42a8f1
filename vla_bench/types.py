"""Plain data types that cross every boundary: observation, action spec, episode spec and results.

Nothing here imports a simulator or a model library.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import math
from dataclasses import dataclass, field
from collections.abc import Mapping
from enum import StrEnum
from typing import Any, Literal

import numpy as np


class VlaBenchError(Exception):
    """A user-facing error: bad config, unknown name, missing assets. Its message says what to do."""


class ActionError(VlaBenchError):
    """A policy returned an action the suite cannot execute (wrong shape, NaN, inf, bad gripper value)."""


class FrameClock:
    """Counts an env's resets and steps, so a ``LazyImages`` knows when the world has moved on."""

    __slots__ = ("tick",)

    def __init__(self) -> None:
        self.tick = 0

    def advance(self) -> None:
        self.tick += 1


class LazyImages(Mapping):
    """One step's camera images, rendered on first read.

    Simulators render every camera at every control step, but a policy that acts in chunks of k actions reads
    one frame in k (the runner executes a chunk without looking), and rendering is most of a step's CPU time.
    A suite hands out this mapping instead of the images: ``render(name)`` makes camera ``name``'s frame as the
    simulator would have at this step, and is called once per camera, on first read. A frame can be read only
    until the env resets or steps again (``clock`` has moved on): reading it later is an error, not a wrong
    image. Pickling (to a policy service or Ray) and deep-copying render every camera first."""

    def __init__(self, names, render, clock: FrameClock, suite: str):
        self._names = tuple(names)
        self._render, self._clock, self._tick, self._suite = render, clock, clock.tick, suite
        self._images: dict[str, np.ndarray] = {}  # rendered so far (a policy may read one camera only)

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._images:
            if key not in self._names:
                raise KeyError(key)
            if self._clock.tick != self._tick:
                raise VlaBenchError(f"{self._suite} observation images were read after the env stepped on; "
                                    "read obs.images (or keep a copy) before the next step")
            self._images[key] = self._render(key)
        return self._images[key]

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    @property
    def rendered(self) -> tuple[str, ...]:
        """The cameras rendered so far."""
        return tuple(self._images)

    def __reduce__(self):
        return (dict, (dict(self),))

    def __deepcopy__(self, memo):
        return {k: v.copy() for k, v in self.items()}


@dataclass(frozen=True)
class ActionSpec:
    """What one action is for a suite: its size, ranges and conventions.

    ``low``/``high`` are the range the suite's official evaluations feed the simulator; the harness
    does not clip (suites decide, as their upstream does). ``gripper_index`` names the gripper entry and
    ``gripper_convention`` spells out its sign (e.g. ``"+1 open, -1 close"``); ``gripper_open`` is the value
    that opens the gripper (what a no-op policy sends).
    """

    dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    mode: Literal["relative", "absolute"] = "relative"
    names: tuple[str, ...] = ()
    gripper_index: int | None = None
    gripper_convention: str = ""
    binary_gripper: bool = False
    gripper_open: float = 1.0
    frame: str = ""

    def __post_init__(self) -> None:
        if len(self.low) != self.dim or len(self.high) != self.dim:
            raise ValueError(f"ActionSpec: low/high must have {self.dim} entries")
        if self.names and len(self.names) != self.dim:
            raise ValueError(f"ActionSpec: names must have {self.dim} entries")

    def validate(self, action: Any) -> np.ndarray:
        """Return the action(s) as a float64 array of shape (k, dim); raise ActionError naming the problem."""
        try:
            raw = np.asarray(action)
            if raw.dtype.kind not in "biuf":  # complex would be cut to its real part, strings parsed
                raise TypeError(f"dtype {raw.dtype} is not a real number type")
            arr = raw.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise ActionError(f"policy returned an action that is not numeric ({type(action).__name__}): {exc}")
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.dim or arr.shape[0] == 0:
            raise ActionError(
                f"policy returned an action of shape {tuple(np.shape(action))}; this suite expects "
                f"({self.dim},) or an action chunk (k, {self.dim}) with k >= 1"
            )
        bad = ~np.isfinite(arr)
        if bad.any():
            row, col = map(int, np.argwhere(bad)[0])
            kind = "NaN" if math.isnan(arr[row, col]) else "inf"
            raise ActionError(f"policy returned {kind} in action {row} of the chunk, dimension {col}")
        return arr

    def check_range(self, arr: np.ndarray) -> np.ndarray:
        """``arr`` (validated) when no entry is more than ``ACTION_RANGE_FACTOR`` times outside its bound;
        ActionError otherwise. The episode loop checks every chunk it executes (a transport does not)."""
        limit = ACTION_RANGE_FACTOR * np.maximum(1.0, np.maximum(np.abs(self.low), np.abs(self.high)))
        wild = np.abs(arr) > limit
        if wild.any():
            row, col = map(int, np.argwhere(wild)[0])
            raise ActionError(f"policy returned {arr[row, col]:.3g} in action {row} of the chunk, dimension {col}: "
                              f"more than {ACTION_RANGE_FACTOR}x outside the action space [{self.low[col]:g}, "
                              f"{self.high[col]:g}] (a bug, not an action; docs/protocols.md: action range)")
        return arr


# An action entry beyond this many times its bound (at least 1) fails the episode like NaN does. Values in between
# reach the simulator as the suite's upstream handles them (LIBERO's controller clips to [-1, 1]; CALVIN and
# SimplerEnv do not clip): docs/protocols.md, "Action range".
ACTION_RANGE_FACTOR = 100


@dataclass
class Observation:
    """What a policy sees at one step.

    ``images``: camera name -> uint8 (H, W, 3), a plain dict or a ``LazyImages`` (rendered when read, readable
    until the env steps again). ``proprio``: the suite's proprioceptive vector.
    ``state``: named low-dimensional arrays (e.g. CALVIN ``robot_obs``/``scene_obs``).
    ``privileged``: simulator ground truth for scripted experts only; the runner fills it only for
    policies that declare ``privileged = True``, so learned policies never see it.
    """

    images: Mapping[str, np.ndarray]
    proprio: np.ndarray
    instruction: str
    state: dict[str, np.ndarray] = field(default_factory=dict)
    depth: dict[str, np.ndarray] = field(default_factory=dict)
    subtask: str | None = None
    subtask_index: int = 0
    step: int = 0
    privileged: dict[str, Any] | None = None


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode, fully determined by data (so it can be listed, audited and resumed).

    ``episode_id`` is unique within (suite, split); ``index`` is its position in the split's official order.
    ``subtasks`` is the chain (CALVIN) or a single task; ``init_state`` is JSON-serialisable.
    """

    suite: str
    split: str
    episode_id: str
    index: int
    task: str
    subtasks: tuple[str, ...]
    seed: int
    instructions: tuple[str, ...] = ()
    init_state: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    max_steps: int = 0

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["subtasks"] = list(self.subtasks)
        d["instructions"] = list(self.instructions)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EpisodeSpec":
        d = dict(d)
        d["subtasks"] = tuple(d.get("subtasks", ()))
        d["instructions"] = tuple(d.get("instructions", ()))
        return cls(**d)


@dataclass
class StepResult:
    """Result of one env step, gymnasium-style: terminated = episode over by its rule, truncated = step limit.

    ``subtask_changed`` is set on the step that completed a subtask and moved a chain to the next one
    (the observation then carries the next instruction).
    """

    obs: Observation
    success: bool
    terminated: bool
    truncated: bool
    subtasks_completed: int = 0
    subtask_changed: bool = False
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


@dataclass
class SubtaskResult:
    name: str
    success: bool
    steps: int


class ErrorKind(StrEnum):
    """Why an episode did not finish normally: stored as its string in ``EpisodeResult.metrics["error_kind"]``,
    read as this enum through ``EpisodeResult.error_kind``."""

    ACTION = "action"        # the policy returned an action the suite cannot execute: never retried
    EPISODE = "episode"      # the policy or the simulator raised during the episode: retried once
    CRASH = "crash"          # the worker process died (a segfault, the time-out's kill): retried once
    SERVICE = "service"      # the policy service or server failed (infrastructure): two more tries
    NODE_LOST = "node_lost"  # a Ray node went away (infrastructure): two more tries


@dataclass
class EpisodeResult:
    """One finished episode as stored. ``error`` is set when the episode did not finish normally."""

    episode_id: str
    index: int
    task: str
    success: bool
    subtasks_completed: int = 0
    steps: int = 0
    wall_time: float = 0.0
    subtasks: list[SubtaskResult] = field(default_factory=list)
    error: str | None = None
    attempt: int = 1
    metrics: dict[str, Any] = field(default_factory=dict)
    video: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def error_kind(self) -> ErrorKind | None:
        """Why the episode did not finish (None when it did, or for a kind this version does not know)."""
        kind = self.metrics.get("error_kind") if self.error is not None else None
        try:
            return ErrorKind(kind) if kind is not None else None
        except ValueError:
            return None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EpisodeResult":
        d = dict(d)
        d["subtasks"] = [SubtaskResult(**s) for s in d.get("subtasks", [])]
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, numpy arrays/scalars, tuples and Paths as plain JSON data (dict keys sorted)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


# Options that are secrets whatever the policy: exact names, not a pattern (``image_keys`` is no secret). A
# policy names its other secrets in its class attribute ``secret_options`` (e.g. ``("hub_pat",)``).
SECRET_OPTIONS = ("api_key", "apikey", "token", "access_token", "auth_token", "hf_token", "password", "passwd",
                  "secret", "client_secret", "credentials")


def secret_names(policy: Any = None) -> frozenset[str]:
    """The option names whose values are secrets for ``policy`` (a class or an object): ``SECRET_OPTIONS``
    and the policy's own ``secret_options``."""
    extra = getattr(policy, "secret_options", ()) or ()
    if isinstance(extra, str):
        extra = (extra,)
    return frozenset(SECRET_OPTIONS) | {str(x).replace("-", "_") for x in extra}


def redact(options: dict[str, Any], secrets: frozenset[str] | tuple[str, ...] = SECRET_OPTIONS) -> dict[str, Any]:
    """The options with every secret's value (``secrets``: names) replaced by a marker saying whether it was set."""
    names = set(secrets)
    return {k: (("<set>" if v not in (None, "") else None) if str(k) in names else v) for k, v in options.items()}


class Configurable:
    """Records a constructor's arguments, defaults filled in, as ``self._options``, for every subclass.

    Suites and policies use it so the manifest records what was built without a hand-written dict; the
    outermost ``__init__`` of a subclass chain wins (a subclass calling ``super().__init__`` keeps its own).
    """

    _options: dict[str, Any]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None or getattr(init, "_records_options", False):
            return
        sig = inspect.signature(init)

        @functools.wraps(init)
        def recording_init(self, *args: Any, **kw: Any) -> None:
            if "_options" not in self.__dict__:
                try:
                    bound = sig.bind(self, *args, **kw)
                except TypeError:
                    bound = None
                if bound is not None:
                    bound.apply_defaults()
                    opts: dict[str, Any] = {}
                    for name, value in list(bound.arguments.items())[1:]:
                        if sig.parameters[name].kind is inspect.Parameter.VAR_KEYWORD:
                            opts.update(value)
                        elif sig.parameters[name].kind is not inspect.Parameter.VAR_POSITIONAL:
                            opts[name] = value
                    self._options = to_jsonable(opts)
            init(self, *args, **kw)

        recording_init._records_options = True  # type: ignore[attr-defined]
        cls.__init__ = recording_init  # type: ignore[method-assign]

    def options(self) -> dict[str, Any]:
        """The constructor options as built (secrets redacted: ``secret_names``)."""
        return redact(dict(getattr(self, "_options", {})), secret_names(self))


@dataclass(frozen=True)
class EvalProtocol:
    """A suite's evaluation protocol as frozen data: everything that decides what a number means.

    The typed fields are what the runner acts on: ``control_hz`` (the control rate, also the video frame
    rate), ``reset_policy_each_subtask`` (CALVIN resets the policy at every subtask of a chain) and
    ``max_steps`` (task -> step limit; each EpisodeSpec carries its own). ``constants`` holds everything
    else for the audit trail (wait steps, seeds, image settings, success rule names). ``deviations`` lists
    named options that differ from the official protocol (empty when official); ``warnings`` are notes
    every report must print above its table (e.g. numbers made with stand-in assets are not official).
    """

    suite: str
    split: str
    version: str
    constants: dict[str, Any] = field(default_factory=dict, hash=False)
    deviations: tuple[str, ...] = ()
    asset_checksums: dict[str, str] = field(default_factory=dict, hash=False)
    control_hz: float = field(default=30.0, kw_only=True)
    reset_policy_each_subtask: bool = field(default=False, kw_only=True)
    max_steps: dict[str, int] = field(default_factory=dict, hash=False, kw_only=True)
    warnings: tuple[str, ...] = field(default=(), kw_only=True)

    def __post_init__(self) -> None:
        if not (isinstance(self.control_hz, (int, float)) and self.control_hz > 0):
            raise ValueError(f"EvalProtocol.control_hz must be positive, got {self.control_hz!r}")

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)

    def fingerprint(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]
