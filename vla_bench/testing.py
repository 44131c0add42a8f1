"""A tiny in-memory suite and a few misbehaving policies, for testing the core without a simulator.

``toy``: a point on a plane must visit a chain of goals (a miniature CALVIN): each subtask has a step limit,
the chain stops at the first failure. Used as ``--suite vla_bench.testing:ToySuite``.
"""
from __future__ import annotations

import os
import time

import numpy as np

from vla_bench.policy import BasePolicy
from vla_bench.suite import EnvConfig, check_split
from vla_bench.types import (
    ActionSpec, EpisodeSpec, EvalProtocol, Observation, StepResult, SubtaskResult, VlaBenchError,
)

GOALS = {"left": (-0.8, 0.0), "right": (0.8, 0.0), "up": (0.0, 0.8), "down": (0.0, -0.8)}


class ToySuite:
    name = "toy"
    default_split = "main"

    def __init__(self, num_episodes: int = 20, chain: int = 3, max_steps: int = 12):
        self._options = {"num_episodes": num_episodes, "chain": chain, "max_steps": max_steps}
        self.num_episodes, self.chain, self.max_steps = num_episodes, chain, max_steps

    def options(self):
        return dict(self._options)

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
        return EvalProtocol(suite="toy", split=check_split(self, split), version="1",
                            constants={"max_steps": self.max_steps, "chain": self.chain,
                                       "reset_policy_each_subtask": True})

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
        self._options = {"fail_every": fail_every, "chunk": chunk, "sleep": sleep}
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
        self._options = {"crash_on": list(crash_on), "mode": mode, "once_dir": once_dir, "until_file": until_file}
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
        self._options = {"kind": kind}
        self.kind = kind

    def act(self, obs):
        dim = self.action_spec.dim
        if self.kind == "shape":
            return np.zeros(dim + 2)
        a = np.zeros(dim)
        a[0] = np.nan if self.kind == "nan" else np.inf
        return a
