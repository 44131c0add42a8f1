"""The CALVIN episode env: one 5-subtask chain per episode on a reused ``CalvinSim`` (spec §6.8).

The sim client is reused, but by default (``fresh_physics=True``) each episode's world is rebuilt at reset, so
an episode's physics does not depend on what ran before in the process: one worker, several workers, any
order and a resume give identical per-episode results, each equal to the official env's first reset in a
fresh process. ``fresh_physics=False`` carries the PyBullet state over episodes, as upstream's loop does.

``reset(spec)`` resets the sim from ``spec.init_state`` (robot_obs/scene_obs, or the condition). ``step(a)``
executes one action, then checks ONLY the current subtask's predicate against the info taken when that
subtask started. On success the chain moves on in place (no reset; fresh start info; ``subtask_changed``;
next instruction). It ends at the first subtask that fails within ``max_steps`` (360; ``truncated``) or after
all 5 (``terminated``, ``success``).

Observation: ``images`` {"rgb_static" 200x200x3, "rgb_gripper" 84x84x3} (only the cameras asked for; a
``LazyImages`` rendered on first read, readable until the next step, unless depth is asked for too),
``proprio`` = robot_obs (15), ``state`` {"robot_obs", "scene_obs"}, ``depth`` {"depth_static", ...} when
asked for. With ``EnvConfig(privileged=True)``, ``obs.privileged`` holds (for scripted experts only):
  robot_obs, scene_obs, info (the full upstream info dict: block poses/velocities/contacts, door, button,
  switch and light states), tcp_pos/tcp_quat/tcp_euler (measured), target_pos/target_euler (the relative-
  action target), gripper_width, gripper_action, blocks {name: uid, pos, quat, euler, aabb},
  table_links {button_link, switch_link, slide_link, drawer_link, led_link, light_link, plank_link,
  base_link: index, pos, quat, aabb}, table_joints {base__slide, base__drawer, base__button, base__switch:
  index, state, limits}, uids, thresholds (button/switch), scene, plus subtask, subtask_index,
  subtask_step, subtask_start_info.
The env object also exposes ``sim`` (``CalvinSim``: ``tcp_pose()``, ``target_pose()``, ``link_pose(name)``,
``link_aabb(name)``, ``get_info()``, ``privileged()``), ``tcp_pose()``, ``last_info`` and ``start_info``
(the info at the start of the current subtask).
"""
from __future__ import annotations

import numpy as np

from vla_bench.suite import EnvConfig
from vla_bench.suites.calvin import oracle, sequences
from vla_bench.suites.calvin.outcome import ChainOutcome
from vla_bench.suites.calvin.protocol import ABSOLUTE_SPEC, EP_LEN, RELATIVE_SPEC
from vla_bench.suites.calvin.sim import CAMERAS, CalvinSim
from vla_bench.types import (ActionError, EpisodeSpec, FrameClock, LazyImages, Observation, StepResult, SubtaskResult,
                             VlaBenchError)


def camera_names(cameras) -> tuple[str, ...]:
    out = []
    for c in (CAMERAS if cameras is None else cameras):
        name = c[4:] if c.startswith("rgb_") else c
        if name not in CAMERAS:
            raise VlaBenchError(f"unknown CALVIN camera {c!r}; available: rgb_static, rgb_gripper")
        out.append(name)
    return tuple(dict.fromkeys(out))


def init_obs(init_state) -> tuple[np.ndarray, np.ndarray]:
    """(robot_obs, scene_obs) from an EpisodeSpec.init_state; clear VlaBenchErrors for bad input."""
    if not isinstance(init_state, dict):
        raise VlaBenchError(f"CALVIN init_state must be a dict, got {type(init_state).__name__}")
    if "robot_obs" in init_state or "scene_obs" in init_state:
        out = []
        for key, n in (("robot_obs", 15), ("scene_obs", 24)):
            try:
                v = np.asarray(init_state[key], dtype=np.float64)
            except KeyError:
                raise VlaBenchError(f"CALVIN init_state has no {key!r} (needs robot_obs (15) and scene_obs (24))")
            except (TypeError, ValueError):
                raise VlaBenchError(f"CALVIN init_state[{key!r}] is not numeric")
            if v.shape != (n,) or not np.isfinite(v).all():
                raise VlaBenchError(f"CALVIN init_state[{key!r}] must be {n} finite numbers, got shape {v.shape}")
            out.append(v)
        if out[1][4] not in (0, 1) or out[1][5] not in (0, 1):
            raise VlaBenchError("CALVIN scene_obs[4:6] (lightbulb, led) must be 0 or 1")
        return out[0], out[1]
    if "condition" in init_state:
        return sequences.condition_to_obs(init_state["condition"])
    raise VlaBenchError("CALVIN init_state needs robot_obs+scene_obs or a condition, got keys "
                        f"{sorted(init_state)}")


class CalvinEpisodeEnv:
    def __init__(self, config: EnvConfig = EnvConfig(), scene: str = "D", action_mode: str = "relative",
                 renderer: str = "tiny", fresh_physics: bool = True):
        if action_mode not in ("relative", "absolute"):
            raise VlaBenchError(f"unknown CALVIN action_mode {action_mode!r}; choose relative or absolute")
        self.config = config
        self.cameras = camera_names(config.cameras)
        self.action_spec = RELATIVE_SPEC if action_mode == "relative" else ABSOLUTE_SPEC
        self.sim = CalvinSim(scene=scene, cameras=self.cameras, image_size=config.image_size, renderer=renderer,
                             fresh_physics=fresh_physics)
        self.tasks = oracle.load_tasks()
        self._outcome = ChainOutcome(self.tasks)  # why a chain failed (suites/calvin/outcome.py)
        self.episode: EpisodeSpec | None = None
        # counts resets and steps: a frame is readable only at its own tick. CALVIN renders every camera at every
        # 30 Hz step; rendering does not touch the physics, so frames nobody reads are skipped (core LazyImages).
        self._clock = FrameClock()
        # depth is rendered with the images, so only an image-only observation is rendered lazily
        self._lazy = bool(self.cameras) and not config.depth

    # ------------------------------------------------------------------ episode API
    def reset(self, episode: EpisodeSpec) -> Observation:
        subtasks = tuple(episode.subtasks)
        if not subtasks:
            raise VlaBenchError(f"CALVIN episode {episode.episode_id!r} has no subtasks")
        unknown = [t for t in subtasks if t not in self.tasks]
        if unknown:
            raise VlaBenchError(f"CALVIN episode {episode.episode_id!r}: unknown subtask(s) {unknown}")
        if episode.instructions and len(episode.instructions) != len(subtasks):
            raise VlaBenchError(f"CALVIN episode {episode.episode_id!r}: {len(episode.instructions)} "
                                f"instructions for {len(subtasks)} subtasks")
        robot_obs, scene_obs = init_obs(episode.init_state)
        self.episode, self.subtasks = episode, subtasks
        self.instructions = tuple(episode.instructions) or subtasks
        self.max_steps = episode.max_steps or EP_LEN
        self.index, self.subtask_step, self.total_steps = 0, 0, 0
        self.results: list[SubtaskResult] = []
        self.done = False
        self._clock.advance()
        obs = self.sim.reset(robot_obs, scene_obs, render=not self._lazy)
        self._info = self.sim.get_info()
        self.start_info = self._info
        self._outcome.reset(obs["robot_obs"])
        return self._observation(obs)

    def step(self, action) -> StepResult:
        if self.episode is None or self.done:
            raise VlaBenchError("CALVIN env: call reset(episode) before step() (and after an episode ends)")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise ActionError(f"CALVIN action must be 7 finite numbers, got shape {np.shape(action)}")
        if self.action_spec.mode == "relative":
            self.sim.apply_action(a)
        else:
            self.sim.apply_action((a[:3], a[3:6], a[6]))
        self._clock.advance()
        raw = self.sim.step_physics(render=bool(self.cameras) and not self._lazy)
        self._info = info = self.sim.get_info()
        self.subtask_step += 1
        self.total_steps += 1
        evaluated = self.index
        name = self.subtasks[evaluated]
        changed = terminated = truncated = False
        start = self.start_info
        if oracle.task_achieved(name, self.start_info, info, self.tasks):
            self.results.append(SubtaskResult(name, True, self.subtask_step))
            self.index += 1
            if self.index == len(self.subtasks):
                terminated = True
            else:
                changed, self.start_info, self.subtask_step = True, info, 0
        elif self.subtask_step >= self.max_steps:
            self.results.append(SubtaskResult(name, False, self.subtask_step))
            truncated = True
        self.done = terminated or truncated
        self._outcome.step(name, start, info, raw["robot_obs"], ended=truncated)
        if changed:
            self._outcome.subtask_started()
        completed = sum(r.success for r in self.results)
        obs = self._observation(raw)
        return StepResult(obs=obs, success=terminated, terminated=terminated, truncated=truncated,
                          subtasks_completed=completed, subtask_changed=changed,
                          info={"subtask": name, "subtask_index": evaluated,
                                "subtask_step": self.subtask_step})

    def summary(self) -> dict:
        completed = sum(r.success for r in self.results)
        failed = next((r.name for r in self.results if not r.success), None)
        return {"subtasks": list(self.results),
                "metrics": {"subtasks_completed": completed, "chain": list(self.subtasks),
                            "failed_subtask": failed, **self._outcome.metrics(failed)}}

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position (3,) and quaternion xyzw (4,)."""
        return self.sim.tcp_pose()

    @property
    def last_info(self) -> dict:
        """The upstream info dict after the last reset/step (what the oracle compared)."""
        return self._info

    def close(self) -> None:
        self.sim.close()

    # ------------------------------------------------------------------ helpers
    def _render(self, key: str):
        return self.sim.render(key[4:])[0]

    def _observation(self, raw: dict) -> Observation:
        i = min(self.index, len(self.subtasks) - 1)
        images = (LazyImages([f"rgb_{c}" for c in self.cameras], self._render, self._clock, "CALVIN") if self._lazy
                  else {k: v for k, v in raw["rgb_obs"].items()})
        depth = dict(raw["depth_obs"]) if self.config.depth else {}
        priv = None
        if self.config.privileged:
            priv = self.sim.privileged(self._info)
            priv.update(subtask=self.subtasks[i], subtask_index=i, subtask_step=self.subtask_step,
                        subtask_start_info=self.start_info)
        return Observation(images=images, proprio=raw["robot_obs"], instruction=self.instructions[i],
                           state={"robot_obs": raw["robot_obs"], "scene_obs": raw["scene_obs"]}, depth=depth,
                           subtask=self.subtasks[i], subtask_index=i, step=self.total_steps, privileged=priv)
