"""Floor baselines: what a success rate looks like without a learned policy, or without its eyes.

* ``constant``: one action every step, from a recorded dataset (``vla-bench record``): its mean action
  (``stat=mean``, the default) or the midpoint of its q01/q99 range (``stat=midpoint``: the action a quantile
  normaliser maps to 0, which is what a VLA whose action decode fails executes, e.g. UD-VLA's fallback chunk).
* ``mean-trajectory``: per task (for a chain: per subtask, restarting at each subtask change), the time-indexed
  mean of the recorded action sequences, replayed open loop. It solves what can be solved without looking.
* ``blind``: any policy (``inner=NAME``; every other option is the inner policy's) with every camera image
  replaced by one fixed frame: the episode's first frame (``frame=first``, the default) or mid-grey
  (``frame=grey``). How much of a policy's success comes from what it sees after the first frame?

Gripper dimensions (the action spec's ``gripper_index``) of ``constant`` and ``mean-trajectory`` are binarised to
the dataset's two recorded extremes, at the midpoint of its q01/q99 range (a mean of open and close is neither;
the midpoint itself is "closed", as UD-VLA's binarisation makes it). All three are ordinary policies: their runs
on the same episodes pair with the policy's in ``vla-bench compare``, and the report marks them as floors.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from vla_bench.policy import Session, SessionPolicy, as_policy
from vla_bench.types import ActionSpec, Observation, VlaBenchError

STATS = ("mean", "midpoint")
FRAMES = ("first", "grey")


@dataclasses.dataclass
class Recording:
    """The actions of a ``vla-bench record`` dataset (no video is read): all frames, and per recorded segment
    (one subtask of one episode, contiguous) its task name and its action sequence."""

    actions: np.ndarray                            # (N, dim)
    segments: list[tuple[str, np.ndarray]]         # (task or subtask name, (T, dim) actions)
    root: Path

    @property
    def tasks(self) -> list[str]:
        return sorted({t for t, _ in self.segments})


def _position_column(names: list[str]) -> str:
    """The column with a frame's position in its chain: ``subtask_position``; recordings made before it was
    renamed (LeRobot reads ``subtask_index`` as an index into meta/subtasks.parquet) called it ``subtask_index``."""
    return "subtask_position" if "subtask_position" in names else "subtask_index"


def read_recording(data: str) -> Recording:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(data)
    if not (root / "meta" / "info.json").exists():
        raise VlaBenchError(f"{data} is not a recorded dataset (no meta/info.json); record one with "
                            "`vla-bench record ... --out DIR` and pass --policy-arg data=DIR")
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    efiles = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files or not efiles:
        raise VlaBenchError(f"{data}: no data/ or meta/episodes/ parquet files (an unfinished recording? rerun "
                            "its `vla-bench record` command)")
    pos = _position_column(pq.read_schema(files[0]).names)
    cols = ["action", "episode_index", pos]
    t = pa.concat_tables([pq.read_table(f, columns=cols) for f in files]).to_pydict()
    eps = pa.concat_tables([pq.read_table(f) for f in efiles]).to_pydict()
    names = {int(e): (list(s) if s else [str(task)]) for e, s, task in
             zip(eps["episode_index"], eps.get("subtasks", [None] * len(eps["episode_index"])),
                 eps.get("source_task", [""] * len(eps["episode_index"])))}
    actions = np.asarray(t["action"], dtype=np.float64)
    ep, sub = np.asarray(t["episode_index"]), np.asarray(t[pos])
    segments = []
    start = 0
    for i in range(1, len(ep) + 1):
        if i == len(ep) or ep[i] != ep[start] or sub[i] != sub[start]:
            chain = names.get(int(ep[start]), [""])
            k = int(sub[start])
            segments.append((chain[k] if k < len(chain) else chain[-1], actions[start:i]))
            start = i
    return Recording(actions, segments, root)


def quantiles(actions: np.ndarray, bins: int = 5000) -> tuple[np.ndarray, np.ndarray]:
    """q01/q99 per dimension, as a VLA's quantile normaliser computes them (the pi0-style histogram of
    ``adapters/udvla/normalize.py``, so that ``stat=midpoint`` is exactly the action its zero maps to)."""
    from vla_bench.adapters.udvla.normalize import ActionNormalizer

    n = ActionNormalizer.fit(actions, bins=bins)
    return n.q01, n.q99


class _RecordedActions(SessionPolicy):
    """Shared by the dataset floors: the gripper rule and the action-size check."""

    cameras = ()   # needs no pixels

    def _fit(self, actions: np.ndarray) -> None:
        self.q01, self.q99 = quantiles(actions)
        self.lo, self.hi = actions.min(0), actions.max(0)

    def reset(self, session: Session) -> None:
        spec = session.action_spec
        if spec.dim != len(self.q01):
            raise VlaBenchError(f"{self.name}: the dataset's actions have {len(self.q01)} dimensions, this suite's "
                                f"{spec.dim} (record the dataset on this suite)")

    def _gripper(self, a: np.ndarray, spec: ActionSpec) -> np.ndarray:
        gi = spec.gripper_index
        if gi is not None:
            mid = 0.5 * (self.q01[gi] + self.q99[gi])
            a[..., gi] = np.where(a[..., gi] > mid, self.hi[gi], self.lo[gi])
        return a


class ConstantPolicy(_RecordedActions):
    """One action every step: the dataset's mean action (``stat=mean``) or its q01/q99 midpoint."""

    name = "constant"
    floor = "one constant action from the recorded dataset, every step"  # the report marks its rows with it

    def __init__(self, data: str, stat: str = "mean"):
        if stat not in STATS:
            raise VlaBenchError(f"constant: stat must be one of {', '.join(STATS)}, got {stat!r}")
        rec = read_recording(data)
        self._options["data"] = str(rec.root.resolve())
        self._fit(rec.actions)
        self.action = self._constant(rec.actions, stat)

    def _constant(self, actions: np.ndarray, stat: str) -> np.ndarray:
        if stat == "mean":
            return actions.mean(0)
        return 0.5 * (0 + 1) * (self.q99 - self.q01) + self.q01  # the quantile normaliser's inverse of 0

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        return self._gripper(self.action.copy(), session.action_spec)

    def config(self) -> dict[str, Any]:
        return {**self.options(), "action": [float(x) for x in self.action]}


class MeanTrajectoryPolicy(_RecordedActions):
    """Per task (per subtask of a chain), the time-indexed mean of the recorded action sequences, open loop:
    step t of a subtask sends the mean of the recorded sequences of that task that last longer than t; after the
    longest one it sends the no-op (zero motion, gripper as at the last step) for relative action spaces and
    holds the last mean action for absolute ones. The subtask clock restarts at each subtask change."""

    name = "mean-trajectory"
    floor = "the recorded mean action sequence of each (sub)task, replayed open loop"

    def __init__(self, data: str):
        rec = read_recording(data)
        self._options["data"] = str(rec.root.resolve())
        self._fit(rec.actions)
        self.table: dict[str, np.ndarray] = {}
        self.counts: dict[str, int] = {}
        for task in rec.tasks:
            seqs = [a for t, a in rec.segments if t == task]
            length = max(len(a) for a in seqs)
            total = np.zeros((length, rec.actions.shape[1]))
            n = np.zeros(length)
            for a in seqs:
                total[:len(a)] += a
                n[:len(a)] += 1
            self.table[task] = total / n[:, None]
            self.counts[task] = len(seqs)

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        st = session.state
        task = obs.subtask or session.episode.task
        if st.get("subtask") != (obs.subtask_index, task):  # a new subtask (or the episode's start)
            if task not in self.table:
                raise VlaBenchError(f"mean-trajectory: the dataset has no recorded sequence of {task!r} (it has "
                                    f"{', '.join(self.table)})")
            st["subtask"], st["t0"] = (obs.subtask_index, task), obs.step
        traj, t = self.table[task], obs.step - st["t0"]
        spec = session.action_spec
        if t < len(traj):
            return self._gripper(traj[t].copy(), spec)
        last = self._gripper(traj[-1].copy(), spec)
        if spec.mode == "absolute":
            return last
        noop = np.zeros(spec.dim)
        if spec.gripper_index is not None:
            noop[spec.gripper_index] = last[spec.gripper_index]
        return noop

    def config(self) -> dict[str, Any]:
        return {**self.options(), "tasks": {t: {"sequences": self.counts[t], "steps": len(self.table[t])}
                                            for t in self.table}}


class BlindPolicy(SessionPolicy):
    """Any policy with its camera images replaced by one fixed frame per episode: the episode's first
    observation (``frame=first``) or mid-grey (128, ``frame=grey``); depth maps likewise. Proprioception and the
    instruction are passed through. ``--policy blind --policy-arg inner=udvla --policy-arg checkpoint=CKPT``."""

    name = "blind"

    def __init__(self, inner: str, frame: str = "first", **options: Any):
        from vla_bench import registry

        self.check_options({"inner": inner, "frame": frame, **options})
        self.inner_name, self.frame = inner, frame
        self.inner = as_policy(registry.make_policy(inner, **options), inner)
        self.name = f"blind({inner})"
        self.privileged = bool(getattr(self.inner, "privileged", False))
        self.cameras = getattr(self.inner, "cameras", None)
        self.image_size = getattr(self.inner, "image_size", None)
        self.floor = f"{inner} with every camera image replaced by {'the first frame' if frame == 'first' else 'grey'}"

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        """Called by ``registry.check_options`` before any worker starts: the inner policy and its options."""
        from vla_bench import registry

        inner = options.get("inner")
        if not inner or not isinstance(inner, str):
            raise VlaBenchError("blind: name the policy to blindfold: --policy-arg inner=NAME (its own options "
                                "follow as further --policy-arg)")
        if inner == "blind":
            raise VlaBenchError("blind: inner=blind blindfolds nothing more; name another policy")
        if options.get("frame", "first") not in FRAMES:
            raise VlaBenchError(f"blind: frame must be one of {', '.join(FRAMES)}, got {options.get('frame')!r}")
        registry.check_options("policy", inner, {k: v for k, v in options.items() if k not in ("inner", "frame")})

    @classmethod
    def training_episodes(cls, inner: str = "", frame: str = "first", **options: Any):
        from vla_bench.runner import training_episodes

        return training_episodes(inner, options) if inner else None

    def _fixed(self, session: Session, obs: Observation) -> Observation:
        fixed = session.state.get("_blind")
        if fixed is None:  # the episode's first observation (kept across CALVIN's per-subtask resets)
            if self.frame == "first":
                fixed = ({k: np.array(v, copy=True) for k, v in obs.images.items()},
                         {k: np.array(v, copy=True) for k, v in (obs.depth or {}).items()})
            else:
                fixed = ({k: np.full(np.shape(v), 128, dtype=np.uint8) for k, v in obs.images.items()},
                         {k: np.zeros(np.shape(v), dtype=np.asarray(v).dtype) for k, v in (obs.depth or {}).items()})
            session.state["_blind"] = fixed
        images, depth = fixed
        missing = [k for k in obs.images if k not in images]
        if missing:  # a camera that appears later: its first frame is the fixed one
            for k in missing:
                images[k] = (np.array(obs.images[k], copy=True) if self.frame == "first"
                             else np.full(np.shape(obs.images[k]), 128, dtype=np.uint8))
        return dataclasses.replace(obs, images={k: images[k] for k in obs.images},
                                   depth={k: depth.get(k, v) for k, v in (obs.depth or {}).items()})

    def reset(self, session: Session) -> None:
        self.inner.reset(session)

    def act_batch(self, sessions: list[Session], observations: list[Observation]) -> list[np.ndarray]:
        return self.inner.act_batch(sessions, [self._fixed(s, o) for s, o in zip(sessions, observations)])

    def end(self, session: Session) -> None:
        self.inner.end(session)
        session.state.pop("_blind", None)

    def config(self) -> dict[str, Any]:
        return {"inner": self.inner_name, "frame": self.frame, **self.inner.config()}

    def close(self) -> None:
        self.inner.close()
