"""A gymnasium view of any suite: ``gymnasium.make``-style driving for users who want their own loop.

    env = SuiteGymEnv("calvin", split="ABC_D")
    obs, info = env.reset(options={"episode": 0})     # episode index in the split's official order
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observations are dicts: ``image_<camera>`` (uint8 HWC), ``proprio``, and ``instruction`` in ``info``
(gymnasium spaces hold no strings that change mid-episode). Reward is 1.0 on the step that completes the
episode and 0 otherwise; ``info["subtasks_completed"]`` and ``info["subtask_changed"]`` follow chains.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from vla_bench import registry
from vla_bench.suite import EnvConfig, check_split
from vla_bench.types import Observation, VlaBenchError


class SuiteGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, suite: str, split: str | None = None, suite_options: dict[str, Any] | None = None,
                 cameras: tuple[str, ...] | None = None, image_size: int | None = None, privileged: bool = False):
        self.suite = registry.make_suite(suite, **(suite_options or {}))
        self.split = check_split(self.suite, split)
        self.episodes = self.suite.episodes(self.split)
        self.env = self.suite.make_env(EnvConfig(cameras=cameras, image_size=image_size, privileged=privileged))
        spec = self.env.action_spec
        self.action_space = gym.spaces.Box(np.asarray(spec.low, np.float64), np.asarray(spec.high, np.float64),
                                           dtype=np.float64)
        first = self.env.reset(self.episodes[0])
        self.observation_space = gym.spaces.Dict(self._spaces(first))
        self._episode = None
        self._last: Observation | None = None

    @staticmethod
    def _spaces(obs: Observation) -> dict[str, gym.Space]:
        spaces: dict[str, gym.Space] = {
            f"image_{k}": gym.spaces.Box(0, 255, shape=np.asarray(v).shape, dtype=np.uint8)
            for k, v in obs.images.items()}
        spaces["proprio"] = gym.spaces.Box(-np.inf, np.inf, shape=np.asarray(obs.proprio).shape, dtype=np.float64)
        return spaces

    def _convert(self, obs: Observation) -> dict[str, np.ndarray]:
        out = {f"image_{k}": np.asarray(v, np.uint8) for k, v in obs.images.items()}
        out["proprio"] = np.asarray(obs.proprio, np.float64)
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        index = (options or {}).get("episode")
        if index is None:
            index = int(self.np_random.integers(len(self.episodes)))
        if not 0 <= index < len(self.episodes):
            raise VlaBenchError(f"episode index {index} out of range 0..{len(self.episodes) - 1}")
        self._episode = self.episodes[index]
        obs = self.env.reset(self._episode)
        self._last = obs
        return self._convert(obs), {"instruction": obs.instruction, "episode": self._episode.episode_id}

    def step(self, action):
        if self._episode is None:
            raise VlaBenchError("call reset() before step()")
        a = self.env.action_spec.check_range(self.env.action_spec.validate(action))
        if len(a) != 1:
            raise VlaBenchError("SuiteGymEnv.step takes one action; execute chunks step by step")
        res = self.env.step(a[0])
        self._last = res.obs
        info = {"instruction": res.obs.instruction, "success": res.success,
                "subtasks_completed": res.subtasks_completed, "subtask_changed": res.subtask_changed, **res.info}
        reward = 1.0 if (res.terminated and res.success) else 0.0
        return self._convert(res.obs), reward, res.terminated, res.truncated, info

    def render(self):
        if self._last is None or not self._last.images:
            return None
        return next(iter(self._last.images.values()))

    def close(self):
        self.env.close()
