"""Baseline policies that work on every suite: random, zero (no-op) and replay."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vla_bench.policy import Session, SessionPolicy
from vla_bench.types import ActionSpec, Observation, VlaBenchError


def _noop(spec: ActionSpec) -> np.ndarray:
    a = np.zeros(spec.dim)
    if spec.gripper_index is not None:
        a[spec.gripper_index] = spec.gripper_open
    if spec.mode == "absolute":
        raise VlaBenchError("the zero policy needs a relative action space; this suite's actions are absolute")
    return a


class RandomPolicy(SessionPolicy):
    """Uniform actions inside the suite's ActionSpec range; the gripper is a random ±1 when binary.

    Seeded per episode from (seed, episode seed) so reruns and resumed runs act identically.
    """

    name = "random"
    floor = "uniform random actions"  # the report marks floor rows with this
    cameras = ()  # needs no pixels: keeps random rollouts fast

    def __init__(self, seed: int = 0, chunk: int = 1, scale: float = 1.0):
        if chunk < 1:
            raise VlaBenchError(f"random policy: chunk must be >= 1, got {chunk}")
        self.seed, self.chunk, self.scale = seed, chunk, scale

    def reset(self, session: Session) -> None:
        if "rng" not in session.state:  # once per episode (CALVIN also resets at every subtask)
            ep = session.episode
            session.state["rng"] = np.random.default_rng([self.seed, ep.seed & 0xFFFFFFFF, ep.index])

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        spec, rng = session.action_spec, session.state["rng"]
        low, high = np.asarray(spec.low), np.asarray(spec.high)
        mid, half = (low + high) / 2, (high - low) / 2 * self.scale
        a = rng.uniform(mid - half, mid + half, size=(self.chunk, spec.dim))
        if spec.gripper_index is not None:
            a[:, spec.gripper_index] = rng.choice([-1.0, 1.0], size=self.chunk)
        return a


class ZeroPolicy(SessionPolicy):
    """The no-op policy: zero motion, gripper held open. A floor for every success rate."""

    name = "zero"
    floor = "the no-op (no motion, gripper open)"
    cameras = ()

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        return _noop(session.action_spec)


class ReplayPolicy(SessionPolicy):
    """Replays recorded actions: a ``.npy`` (T, dim) array for every episode, or an ``.npz`` with one
    array per episode id. After the recording runs out it sends no-ops."""

    name = "replay"
    cameras = ()

    def __init__(self, path: str, chunk: int = 1):
        p = Path(path)
        if not p.exists():
            raise VlaBenchError(f"replay policy: no such file {path!r} (give a .npy or .npz of actions)")
        if p.suffix == ".npy":
            self.table = {None: np.load(p)}
        elif p.suffix == ".npz":
            with np.load(p) as z:
                self.table = {k: z[k] for k in z.files}
        else:
            raise VlaBenchError(f"replay policy: {path!r} must be .npy or .npz")
        self._options["path"] = str(p.resolve())  # the file as found, wherever the run started
        self.chunk = chunk

    def reset(self, session: Session) -> None:
        episode, action_spec = session.episode, session.action_spec
        actions = self.table.get(episode.episode_id, self.table.get(None))
        if actions is None:
            raise VlaBenchError(f"replay policy: the recording has no actions for episode {episode.episode_id!r}")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != action_spec.dim:
            raise VlaBenchError(
                f"replay policy: recorded actions have shape {actions.shape}, the suite needs (T, {action_spec.dim})"
            )
        session.state["actions"] = actions

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        # Index by the episode step the runner reports, not a private counter: CALVIN resets policies at
        # every subtask and the runner drops the rest of a chunk when a subtask changes.
        t, actions = obs.step, session.state["actions"]
        if t >= len(actions):
            return _noop(session.action_spec)
        return actions[t:t + self.chunk]
