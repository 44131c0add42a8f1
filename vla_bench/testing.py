"""A tiny in-memory suite and a few misbehaving policies, for testing the core without a simulator.

``toy``: a point on a plane must visit a chain of goals (a miniature CALVIN): each subtask has a step limit,
the chain stops at the first failure. Used as ``--suite vla_bench.testing:ToySuite``.

``check_suite`` / ``check_env``: the one contract checker for every suite (like gymnasium's env checker).
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from vla_bench.policy import BasePolicy, SessionPolicy
from vla_bench.suite import EnvConfig, EpisodeEnv, ReportLayout, Suite, check_split, default_layout
from vla_bench.types import (
    ActionError, ActionSpec, Configurable, EpisodeSpec, EvalProtocol, Observation, StepResult, SubtaskResult,
    VlaBenchError,
)

GOALS = {"left": (-0.8, 0.0), "right": (0.8, 0.0), "up": (0.0, 0.8), "down": (0.0, -0.8)}


class ToySuite(Configurable):
    name = "toy"
    default_split = "main"
    report = default_layout("toy")
    packages = ()

    def __init__(self, num_episodes: int = 20, chain: int = 3, max_steps: int = 12):
        self.num_episodes, self.chain, self.max_steps = num_episodes, chain, max_steps

    def splits(self):
        return ["main", "other"]

    def tasks(self, split):
        check_split(self, split)
        return list(GOALS)

    def episodes(self, split):
        split = check_split(self, split)
        rng = np.random.RandomState(0 if split == "main" else 1)
        names = list(GOALS)
        out = []
        for i in range(self.num_episodes):
            chain = tuple(names[j] for j in rng.permutation(len(names))[: self.chain])
            out.append(EpisodeSpec(
                suite="toy", split=split, episode_id=f"ep{i:03d}", index=i, task=chain[0], subtasks=chain,
                seed=i, instructions=tuple(f"go {c}" for c in chain), init_state={"xy": [0.0, 0.0]},
                max_steps=self.max_steps,
            ))
        return out

    def protocol(self, split):
        return EvalProtocol(suite="toy", split=check_split(self, split), version="1", control_hz=10,
                            reset_policy_each_subtask=True, max_steps={g: self.max_steps for g in GOALS},
                            constants={"chain": self.chain})

    def make_env(self, config: EnvConfig):
        return ToyEnv(config)


class ToyEnv:
    action_spec = ActionSpec(dim=3, low=(-1, -1, -1), high=(1, 1, 1), names=("dx", "dy", "gripper"),
                             gripper_index=2, gripper_convention="+1 open, -1 close")

    def __init__(self, config: EnvConfig):
        self.config = config

    def reset(self, episode: EpisodeSpec) -> Observation:
        xy = episode.init_state.get("xy")
        if xy is None or len(xy) != 2:
            raise VlaBenchError(f"toy: bad init_state {episode.init_state!r}")
        self.ep, self.xy, self.k, self.t, self.results = episode, np.array(xy, float), 0, 0, []
        return self._obs()

    def _obs(self) -> Observation:
        images = {}
        if self.config.cameras is None or "top" in (self.config.cameras or ()):
            img = np.zeros((16, 16, 3), np.uint8)
            u, v = (np.clip((self.xy + 1) / 2 * 15, 0, 15)).astype(int)
            img[v, u] = 255
            images["top"] = img
        name = self.ep.subtasks[min(self.k, len(self.ep.subtasks) - 1)]
        priv = {"xy": self.xy.copy(), "goal": np.array(GOALS[name])} if self.config.privileged else None
        return Observation(images=images, proprio=self.xy.copy(), instruction=f"go {name}", subtask=name,
                           subtask_index=self.k, step=self.t, privileged=priv)

    def step(self, action) -> StepResult:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,) or not np.isfinite(a).all():
            raise ActionError(f"toy: an action is 3 finite numbers, got shape {a.shape}")
        self.xy = np.clip(self.xy + 0.25 * np.clip(np.asarray(action)[:2], -1, 1), -1, 1)
        self.t += 1
        name = self.ep.subtasks[self.k]
        steps_in = self.t - sum(r.steps for r in self.results)
        changed = terminated = truncated = False
        if np.linalg.norm(self.xy - GOALS[name]) < 0.15:
            self.results.append(SubtaskResult(name, True, steps_in))
            self.k += 1
            terminated = self.k == len(self.ep.subtasks)
            changed = not terminated
        elif steps_in >= self.ep.max_steps:
            self.results.append(SubtaskResult(name, False, steps_in))
            truncated = True
        return StepResult(obs=self._obs(), success=self.k == len(self.ep.subtasks), terminated=terminated,
                          truncated=truncated, subtasks_completed=self.k, subtask_changed=changed)

    def summary(self):
        return {"subtasks": list(self.results), "metrics": {"final_xy": self.xy.round(3).tolist()}}

    def close(self):
        pass


class ToyExpert(BasePolicy):
    """Moves straight to the goal; with ``fail_every`` > 0 it stands still on every n-th episode's 2nd subtask."""

    name = "toy-expert"
    privileged = True
    cameras = ()

    def __init__(self, fail_every: int = 0, chunk: int = 1, sleep: float = 0.0):
        self.fail_every, self.chunk, self.sleep = fail_every, chunk, sleep

    def act(self, obs):
        if self.sleep:
            time.sleep(self.sleep)
        d = obs.privileged["goal"] - obs.privileged["xy"]
        if self.fail_every and self.episode.index % self.fail_every == 0 and obs.subtask_index == 1:
            d = np.zeros(2)
        a = np.concatenate([np.clip(d / 0.25, -1, 1), [1.0]])
        return np.repeat(a[None], self.chunk, axis=0)


class CrashPolicy(BasePolicy):
    """Kills its own process (as a segfaulting simulator would) on the listed episode indices.

    ``once_dir``: crash only the first time per episode; ``until_file``: crash until that file exists."""

    name = "crash"
    cameras = ()

    def __init__(self, crash_on: list[int] = (1,), mode: str = "exit", once_dir: str | None = None,
                 until_file: str | None = None):
        self.crash_on, self.mode, self.once_dir, self.until_file = set(crash_on), mode, once_dir, until_file

    def act(self, obs):
        if self.until_file and os.path.exists(self.until_file):
            return np.zeros(self.action_spec.dim)
        if self.episode.index in self.crash_on:
            marker = os.path.join(self.once_dir, f"crashed{self.episode.index}") if self.once_dir else None
            if marker is None or not os.path.exists(marker):
                if marker:
                    open(marker, "w").close()
                if self.mode == "raise":
                    raise RuntimeError(f"policy exploded on episode {self.episode.index}")
                if self.mode == "segv":
                    import ctypes
                    ctypes.string_at(0)
                os._exit(3)
        return np.zeros(self.action_spec.dim)


class BadActionPolicy(BasePolicy):
    """Returns a malformed action: ``kind`` = shape | nan | inf."""

    name = "bad-action"
    cameras = ()

    def __init__(self, kind: str = "shape"):
        self.kind = kind

    def act(self, obs):
        dim = self.action_spec.dim
        if self.kind == "shape":
            return np.zeros(dim + 2)
        a = np.zeros(dim)
        a[0] = np.nan if self.kind == "nan" else np.inf
        return a


# ------------------------------------------------------------------------------------------ contract checks

# (LIBERO's `libero.libero.benchmark` task map is metadata: numpy and yaml, no simulator)
SIMULATOR_MODULES = ("pybullet", "mujoco", "robosuite", "mani_skill", "sapien", "torch")


def check_suite(suite: Suite, split: str | None = None, max_episodes: int = 3) -> list[EpisodeSpec]:
    """Assert that ``suite`` keeps the Suite contract on ``split`` without building its env; returns a few
    episodes for ``check_env``. Raises AssertionError naming the broken rule."""
    assert isinstance(suite, Suite), f"{type(suite).__name__} lacks Suite members"
    assert isinstance(suite.report, ReportLayout), f"{suite.name}: report must be a ReportLayout"
    assert all(isinstance(p, str) for p in suite.packages), f"{suite.name}: packages must be names"
    splits = suite.splits()
    assert suite.default_split in splits, f"{suite.name}: default split {suite.default_split!r} not in {splits}"
    split = check_split(suite, split)
    try:
        check_split(suite, "no-such-split")
    except VlaBenchError:
        pass
    else:
        raise AssertionError(f"{suite.name}: an unknown split must raise VlaBenchError")
    tasks = suite.tasks(split)
    assert tasks and len(set(tasks)) == len(tasks), f"{suite.name}/{split}: tasks must be unique and non-empty"
    eps = suite.episodes(split)
    assert eps, f"{suite.name}/{split}: no episodes"
    ids = [e.episode_id for e in eps]
    assert len(set(ids)) == len(ids), f"{suite.name}/{split}: episode ids repeat"
    assert [e.index for e in eps] == list(range(len(eps))), f"{suite.name}/{split}: index must be 0..n-1 in order"
    proto = suite.protocol(split)
    for e in eps:
        assert e.suite == suite.name and e.split == split, f"{e.episode_id}: suite/split {e.suite}/{e.split}"
        assert e.task in tasks, f"{e.episode_id}: task {e.task!r} is not one of the split's tasks"
        assert e.subtasks and e.max_steps > 0, f"{e.episode_id}: needs subtasks and a positive max_steps"
        for t in e.subtasks:
            if proto.max_steps:
                assert proto.max_steps.get(t) == e.max_steps, \
                    f"{e.episode_id}: max_steps {e.max_steps} differs from the protocol's {proto.max_steps.get(t)}"
        assert EpisodeSpec.from_dict(e.to_dict()) == e, f"{e.episode_id}: does not round-trip through to_dict"
        assert json.loads(json.dumps(e.to_dict())) == e.to_dict(), f"{e.episode_id}: not JSON-serialisable"
    assert isinstance(proto, EvalProtocol) and proto.suite == suite.name and proto.split == split
    assert proto.control_hz > 0
    assert proto.fingerprint() == suite.protocol(split).fingerprint(), f"{suite.name}: fingerprint not stable"
    assert json.loads(json.dumps(proto.to_dict())) == proto.to_dict(), f"{suite.name}: protocol not JSON data"
    opts = suite.options()
    assert json.loads(json.dumps(opts)) == opts, f"{suite.name}: options() must be JSON data"
    assert all(isinstance(d, str) and d for d in proto.deviations), f"{suite.name}: deviations must be strings"
    return eps[:max_episodes]


def check_env(env: EpisodeEnv, episodes: list[EpisodeSpec], steps: int = 3) -> None:
    """Assert that ``env`` keeps the EpisodeEnv contract: reset/step/summary shapes, a bad action raises
    ActionError, step after the end is refused. Runs ``steps`` no-op steps of each episode."""
    assert isinstance(env, EpisodeEnv), f"{type(env).__name__} lacks EpisodeEnv members"
    spec = env.action_spec
    noop = np.zeros(spec.dim)
    if spec.gripper_index is not None:
        noop[spec.gripper_index] = spec.gripper_open
    for ep in episodes:
        obs = env.reset(ep)
        assert isinstance(obs, Observation), "reset() must return an Observation"
        _check_obs(obs)
        for _ in range(steps):
            res = env.step(noop)
            assert isinstance(res, StepResult), "step() must return a StepResult"
            _check_obs(res.obs)
            assert isinstance(res.success, bool) and 0 <= res.subtasks_completed <= len(ep.subtasks)
            if res.done:
                break
        summary = env.summary()
        assert set(summary) <= {"subtasks", "metrics"}, f"summary() keys {sorted(summary)}"
        assert all(isinstance(s, SubtaskResult) for s in summary.get("subtasks", []))
        json.dumps(summary.get("metrics", {}))
    env.reset(episodes[0])
    for bad in (np.zeros(spec.dim + 1), np.full(spec.dim, np.nan)):
        try:
            env.step(bad)
        except ActionError:
            pass
        else:
            raise AssertionError(f"step({bad!r}) must raise ActionError")


def _check_obs(obs: Observation) -> None:
    for name, img in obs.images.items():
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, f"image {name}: {img.dtype} {img.shape}"
    assert np.asarray(obs.proprio).ndim == 1, "proprio must be a vector"
    assert isinstance(obs.instruction, str)
    for k, v in obs.state.items():
        assert isinstance(v, np.ndarray), f"state[{k!r}] must be an array"


class BatchingToyExpert(SessionPolicy):
    """ToyExpert as a session-native, batched policy: each ``act_batch`` costs ``base_ms + per_item_ms * B``
    (sleeping), appends its batch size to ``log`` (a file) and, with ``crash_on``, kills its own process the
    first time it sees that episode index (``once_dir`` holds the marker)."""

    name = "toy-batching"
    privileged = True
    cameras = ()

    def __init__(self, base_ms: float = 0.0, per_item_ms: float = 0.0, log: str | None = None,
                 crash_on: int | None = None, once_dir: str | None = None):
        self.base_ms, self.per_item_ms, self.log = base_ms, per_item_ms, log
        self.crash_on, self.once_dir = crash_on, once_dir

    def reset(self, session) -> None:
        session.state["calls"] = 0

    def act_batch(self, sessions, observations):
        if self.base_ms or self.per_item_ms:
            time.sleep((self.base_ms + self.per_item_ms * len(sessions)) / 1000.0)
        if self.log:
            with open(self.log, "a") as f:
                f.write(f"{len(sessions)}\n")
        out = []
        for s, obs in zip(sessions, observations):
            if self.crash_on is not None and s.episode.index == self.crash_on:
                marker = os.path.join(self.once_dir or ".", f"crashed{s.episode.index}")
                if not os.path.exists(marker):
                    open(marker, "w").close()
                    os._exit(5)
            s.state["calls"] = s.state.get("calls", 0) + 1
            d = obs.privileged["goal"] - obs.privileged["xy"]
            out.append(np.concatenate([np.clip(d / 0.25, -1, 1), [1.0]]))
        return out


class SyntheticModel(SessionPolicy):
    """A stand-in for a big model: each ``act_batch`` of B observations sleeps ``base_ms + per_item_ms * B``
    (no CPU) and returns no-op actions. For measuring batching, not for scores."""

    name = "synthetic"
    cameras = ()

    def __init__(self, base_ms: float = 50.0, per_item_ms: float = 2.0, chunk: int = 1):
        self.base_ms, self.per_item_ms, self.chunk = base_ms, per_item_ms, chunk

    def act_batch(self, sessions, observations):
        if self.base_ms or self.per_item_ms:
            time.sleep((self.base_ms + self.per_item_ms * len(sessions)) / 1000.0)
        out = []
        for s in sessions:
            a = np.zeros((self.chunk, s.action_spec.dim))
            if s.action_spec.gripper_index is not None:
                a[:, s.action_spec.gripper_index] = s.action_spec.gripper_open
            out.append(a)
        return out


class ImageChunks(SessionPolicy):
    """A deterministic policy that looks: every ``chunk`` steps it reads every camera and returns ``chunk``
    copies of one small action computed from the pixels (so what it sees decides where the arm goes), and
    appends ``episode_id step sha256`` of the frames it read to ``log``. Two runs that read the same frames
    write the same log and act identically (lazy frames vs a run whose video reads every frame)."""

    name = "image-chunks"

    def __init__(self, chunk: int = 10, log: str | None = None, gain: float = 0.4):
        self.chunk, self.log, self.gain = int(chunk), log, float(gain)

    def act(self, session, obs: Observation) -> np.ndarray:
        import hashlib

        spec = session.action_spec
        a = np.zeros(spec.dim)
        if spec.gripper_index is not None:
            a[spec.gripper_index] = spec.gripper_open
        digest = hashlib.sha256()
        for name in sorted(obs.images):
            img = np.asarray(obs.images[name])
            digest.update(name.encode() + img.tobytes())
            # the brightness of the image's left half against its right, of its top against its bottom
            h, w = img.shape[:2]
            cue = np.array([img[:, : w // 2].mean() - img[:, w // 2:].mean(),
                            img[: h // 2].mean() - img[h // 2:].mean()]) / 32.0
            a[:2] += self.gain * np.tanh(cue)
        a[2] = -0.1
        if self.log:
            with open(self.log, "a") as f:
                f.write(f"{session.episode.episode_id} {obs.step} {digest.hexdigest()}\n")
        lo, hi = np.asarray(spec.low, float), np.asarray(spec.high, float)
        return np.repeat(np.clip(a, lo, hi)[None], self.chunk, axis=0)


class ReadEveryFrame:
    """An episode observer that reads every camera image at every step, as a video writer or a recorder does
    (``EvalConfig.observers``): with it, a run renders every frame; without it, only the frames a policy reads."""

    def start(self, spec, obs) -> None:
        self._read(obs)

    def step(self, obs, res) -> None:
        self._read(obs)

    def end(self, result) -> None:
        pass

    @staticmethod
    def _read(obs) -> None:
        for name in obs.images:
            obs.images[name]
