"""Helpers every adapter shares: action-chunk execution, observation history and image resizing.

Chunk execution wrappers (each is a Policy around a Policy that returns action chunks (k, dim)):

* ``OpenLoopChunks``: hand the runner the first ``replan_steps`` actions of every chunk; the runner executes
  them open-loop and asks again (openpi's LIBERO client: chunk of 10, replan every 5).
* ``ActionQueue``: the same schedule, but one action per ``act`` call (for code that steps one action at a
  time, or to let a wrapper see every observation).
* ``TemporalEnsemble``: query every step and average all predictions made for the current step with ACT's
  weights ``exp(-decay * i)``, i = 0 for the oldest prediction.

``wrap_chunking(policy, execution=..., ...)`` builds one from options. All of them drop queued actions at
``reset`` and when ``obs.subtask_index`` changes (a chain's next subtask gets fresh predictions).
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from vla_bench.types import ActionError, ActionSpec, EpisodeSpec, Observation, VlaBenchError


def as_chunk(action: Any) -> np.ndarray:
    """An action (dim,) or chunk (k, dim) as a float64 (k, dim) array."""
    arr = np.asarray(action, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ActionError(f"expected an action (dim,) or an action chunk (k, dim), got shape {arr.shape}")
    return arr


class PolicyWrapper:
    """Delegates the Policy API to ``self.policy``; subclasses change ``act``."""

    def __init__(self, policy: Any, **options: Any):
        self.policy = policy
        self._options = options

    name = property(lambda self: getattr(self.policy, "name", "policy"))
    privileged = property(lambda self: bool(getattr(self.policy, "privileged", False)))
    cameras = property(lambda self: getattr(self.policy, "cameras", None))
    image_size = property(lambda self: getattr(self.policy, "image_size", None))

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        self.policy.reset(episode, action_spec)

    def act(self, obs: Observation) -> np.ndarray:
        return self.policy.act(obs)

    def act_batch(self, observations: list[Observation]) -> list[np.ndarray]:
        return [self.act(o) for o in observations]

    def config(self) -> dict[str, Any]:
        inner = getattr(self.policy, "config", None)
        cfg = dict(inner()) if callable(inner) else {}
        cfg[type(self).__name__] = dict(self._options)
        return cfg

    def close(self) -> None:
        getattr(self.policy, "close", lambda: None)()

    def __getattr__(self, item: str) -> Any:  # anything else (e.g. server metadata) comes from the inner policy
        if item == "policy":
            raise AttributeError(item)
        return getattr(self.policy, item)


def _check_positive(name: str, value: int | None) -> None:
    if value is not None and (not isinstance(value, (int, np.integer)) or value < 1):
        raise VlaBenchError(f"{name} must be a positive integer or None, got {value!r}")


class OpenLoopChunks(PolicyWrapper):
    """Truncate every chunk to ``chunk_size`` (the model's horizon) then return its first ``replan_steps``."""

    def __init__(self, policy: Any, chunk_size: int | None = None, replan_steps: int | None = None):
        _check_positive("chunk_size", chunk_size)
        _check_positive("replan_steps", replan_steps)
        super().__init__(policy, chunk_size=chunk_size, replan_steps=replan_steps)
        self.chunk_size, self.replan_steps = chunk_size, replan_steps

    def act(self, obs: Observation) -> np.ndarray:
        chunk = as_chunk(self.policy.act(obs))[: self.chunk_size]
        return chunk[: self.replan_steps]


class ActionQueue(PolicyWrapper):
    """Query the policy when the queue is empty, queue the first ``replan_steps`` actions, pop one per call."""

    def __init__(self, policy: Any, chunk_size: int | None = None, replan_steps: int | None = None):
        _check_positive("chunk_size", chunk_size)
        _check_positive("replan_steps", replan_steps)
        super().__init__(policy, chunk_size=chunk_size, replan_steps=replan_steps)
        self.chunk_size, self.replan_steps = chunk_size, replan_steps
        self.queue: deque[np.ndarray] = deque()
        self._subtask = None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        self.queue.clear()
        self._subtask = None
        super().reset(episode, action_spec)

    def act(self, obs: Observation) -> np.ndarray:
        if obs.subtask_index != self._subtask:
            self.queue.clear()
            self._subtask = obs.subtask_index
        if not self.queue:
            chunk = as_chunk(self.policy.act(obs))[: self.chunk_size]
            self.queue.extend(chunk[: self.replan_steps])
        return self.queue.popleft()


class TemporalEnsemble(PolicyWrapper):
    """ACT's temporal ensembling: one query per step, a weighted mean of every prediction for this step."""

    def __init__(self, policy: Any, chunk_size: int | None = None, decay: float = 0.01):
        _check_positive("chunk_size", chunk_size)
        if not np.isfinite(decay):
            raise VlaBenchError(f"ensemble decay must be finite, got {decay!r}")
        super().__init__(policy, chunk_size=chunk_size, decay=decay)
        self.chunk_size, self.decay = chunk_size, float(decay)
        self.history: deque[tuple[int, np.ndarray]] = deque()
        self.t, self._subtask = 0, None

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        self.history.clear()
        self.t, self._subtask = 0, None
        super().reset(episode, action_spec)

    def act(self, obs: Observation) -> np.ndarray:
        if obs.subtask_index != self._subtask:
            self.history.clear()
            self._subtask = obs.subtask_index
        chunk = as_chunk(self.policy.act(obs))[: self.chunk_size]
        self.history.append((self.t, chunk))
        while self.history and self.t - self.history[0][0] >= len(self.history[0][1]):
            self.history.popleft()  # oldest chunk no longer covers this step
        preds = np.stack([c[self.t - start] for start, c in self.history])  # oldest first
        weights = np.exp(-self.decay * np.arange(len(preds)))
        self.t += 1
        return (weights[:, None] * preds).sum(0) / weights.sum()


EXECUTIONS = {"open_loop": OpenLoopChunks, "queue": ActionQueue, "ensemble": TemporalEnsemble}


def wrap_chunking(policy: Any, execution: str = "open_loop", chunk_size: int | None = None,
                  replan_steps: int | None = None, ensemble_decay: float = 0.01) -> Any:
    """Wrap ``policy`` with one chunk-execution scheme; open_loop with no limits returns the policy itself."""
    if execution not in EXECUTIONS:
        raise VlaBenchError(f"unknown chunk execution {execution!r}; choose one of {', '.join(EXECUTIONS)}")
    if execution == "ensemble":
        if replan_steps not in (None, 1):
            raise VlaBenchError("temporal ensembling queries every step: leave replan_steps unset")
        return TemporalEnsemble(policy, chunk_size=chunk_size, decay=ensemble_decay)
    if execution == "open_loop" and chunk_size is None and replan_steps is None:
        return policy
    return EXECUTIONS[execution](policy, chunk_size=chunk_size, replan_steps=replan_steps)


# ------------------------------------------------------------------------------------------ history

class ObservationHistory:
    """The last ``length`` observations of an episode; before it fills, the oldest one is repeated
    (so a model with a fixed context always gets ``length`` frames)."""

    def __init__(self, length: int):
        _check_positive("history length", length)
        self.length = int(length)
        self.frames: deque[Observation] = deque(maxlen=self.length)

    def clear(self) -> None:
        self.frames.clear()

    def push(self, obs: Observation) -> None:
        self.frames.append(obs)

    def __len__(self) -> int:
        return len(self.frames)

    def observations(self) -> list[Observation]:
        if not self.frames:
            raise VlaBenchError("observation history is empty: push an observation first")
        frames = list(self.frames)
        return [frames[0]] * (self.length - len(frames)) + frames

    def images(self, camera: str) -> np.ndarray:
        """(length, H, W, 3) uint8 frames of one camera, oldest first."""
        obs = self.observations()
        missing = [i for i, o in enumerate(obs) if camera not in o.images]
        if missing:
            raise VlaBenchError(f"observation history: camera {camera!r} missing (have {sorted(obs[-1].images)})")
        return np.stack([o.images[camera] for o in obs])

    def proprio(self) -> np.ndarray:
        """(length, d) proprioceptive vectors, oldest first."""
        return np.stack([np.asarray(o.proprio, dtype=np.float64) for o in self.observations()])


# ------------------------------------------------------------------------------------------ images

def resize_image(image: np.ndarray, height: int, width: int, pad: bool = True) -> np.ndarray:
    """Bilinear resize of a uint8 (H, W, C) image with PIL, as openpi's ``image_tools``.

    ``pad=True`` keeps the aspect ratio and pads with black (``tf.image.resize_with_pad``); sizes use
    openpi's integer truncation so results match its client pixel for pixel.
    """
    from PIL import Image

    image = np.asarray(image)
    if image.shape[:2] == (height, width):
        return image
    if image.dtype != np.uint8:
        raise VlaBenchError(f"resize_image needs a uint8 image, got {image.dtype}")
    pil = Image.fromarray(image)
    if not pad:
        return np.asarray(pil.resize((width, height), resample=Image.BILINEAR))
    cur_w, cur_h = pil.size
    ratio = max(cur_w / width, cur_h / height)
    new_h, new_w = int(cur_h / ratio), int(cur_w / ratio)
    resized = pil.resize((new_w, new_h), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (width, height), 0)
    canvas.paste(resized, (max(0, int((width - new_w) / 2)), max(0, int((height - new_h) / 2))))
    return np.asarray(canvas)
