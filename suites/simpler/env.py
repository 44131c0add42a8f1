"""The SimplerEnv-WidowX episode env: ManiSkill3 Bridge tasks behind the harness's EpisodeEnv contract.

Imported only by `SimplerSuite.make_env`; it sets MS_ASSET_DIR before importing mani_skill.

One ManiSkill env per task is built lazily and cached inside this EpisodeEnv (a worker's episodes span the
four tasks; each is a different ManiSkill class). ManiSkill3 keeps the green-screen photo and the list of
objects kept from it in class attributes shared by every Bridge env of a process, so a second env would
overwrite the first one's background. Each cached env is therefore an instance of its own throw-away
subclass that carries fresh copies of those attributes, which keeps the four envs independent.

Camera frames are rendered when read: ``step`` leaves the camera undrawn and an observation's ``images`` is a
``LazyImages`` that runs ManiSkill's sensor path (overlay included) on first read, until the next step.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from vla_bench.suite import EnvConfig
from vla_bench.suites.simpler.assets import use_asset_dir
from vla_bench.suites.simpler.outcome import FlagOutcome
from vla_bench.suites.simpler.protocol import ACTION_SPEC
from vla_bench.suites.simpler.tasks import CAMERA, CONTROL_MODE, TASKS, BridgeTask
from vla_bench.types import (ActionError, EpisodeSpec, FrameClock, LazyImages, Observation, StepResult, SubtaskResult,
                             VlaBenchError)

FINGER_CLOSED, FINGER_OPEN = 0.015, 0.037
_PHYSICS_OBS_MODES = ["rgb+segmentation", "state_dict", "state", "none"]


def _has_nvidia() -> bool:
    return os.path.exists("/dev/nvidiactl") or os.path.exists("/dev/nvidia0")


def default_render_backend() -> str:
    # Without a CUDA device SAPIEN renders through Vulkan on Mesa lavapipe: "cpu" is the direct way there.
    return "gpu" if _has_nvidia() else "cpu"


def _install_pci_wrapper() -> None:
    """Let render_backend="pci:<bus>" name one Vulkan device; ManiSkill's parser allows a single ':'."""
    import sapien
    from mani_skill.envs import sapien_env
    from mani_skill.envs.utils.system import backend

    original = backend.parse_sim_and_render_backend
    if getattr(original, "_vla_bench_pci", False):
        return

    def parse(sim_backend: str, render_backend: str):
        if not render_backend.startswith("pci:"):
            return original(sim_backend, render_backend)
        info = original(sim_backend, "none")
        info.render_device = sapien.Device(render_backend)
        info.render_backend = render_backend
        return info

    parse._vla_bench_pci = True
    backend.parse_sim_and_render_backend = parse
    sapien_env.parse_sim_and_render_backend = parse  # imported by name there


def _obs_without_sensor_data(self, info: dict, apply_texture_transforms: bool = True) -> dict:
    """ManiSkill's observation with its camera left undrawn: frames are rendered when read (``LazyImages``).
    Rendering touches no physics, so a frame drawn before the next step is the one ``step`` would have drawn."""
    return dict(agent=self._get_obs_agent(), extra=self._get_obs_extra(info))


def _pose7(pose) -> np.ndarray:
    return pose.raw_pose[0].detach().cpu().numpy().astype(np.float64)


class SimplerEpisodeEnv:
    action_spec = ACTION_SPEC

    def __init__(self, suite, config: EnvConfig, lazy: bool = True):
        self._outcome = FlagOutcome()
        cameras = (CAMERA,) if config.cameras is None else tuple(config.cameras)
        unknown = [c for c in cameras if c != CAMERA]
        if unknown:
            raise VlaBenchError(f"simpler: unknown camera(s) {', '.join(unknown)}; the Bridge tasks have {CAMERA!r}")
        if config.depth:
            raise VlaBenchError("simpler: depth images are not offered (the official protocol uses RGB only)")
        if config.image_size is not None and config.image_size < 8:
            raise VlaBenchError(f"simpler: image_size {config.image_size} is too small")
        self.suite = suite
        self.config = config
        self.render = bool(cameras)
        # lazy=False renders the camera (and the overlay) inside every env.step, as upstream's loop does
        self.lazy = bool(lazy) and self.render
        self._clock = FrameClock()
        self.render_backend = suite.render_backend or default_render_backend()
        self.asset_dir = use_asset_dir()  # raises with what to do before ManiSkill could prompt for a download
        if self.render and self.render_backend.startswith("pci:"):
            _install_pci_wrapper()
        import mani_skill.envs  # noqa: F401  (registers the Bridge tasks)

        self._sims: dict[str, Any] = {}
        self._task: BridgeTask | None = None
        self._episode: EpisodeSpec | None = None

    # -- ManiSkill envs -------------------------------------------------------------------------------------
    def sim(self, env_id: str):
        """The (cached) ManiSkill env of a task, built on first use."""
        if env_id not in self._sims:
            from mani_skill.utils.registration import REGISTERED_ENVS

            base = REGISTERED_ENVS[env_id].cls
            attrs: dict[str, Any] = {"_rgb_overlay_images": {}, "_objects_to_remove_from_greenscreen": []}
            kwargs: dict[str, Any] = dict(num_envs=1, sim_backend="physx_cpu", control_mode=CONTROL_MODE)
            if self.render:
                kwargs.update(obs_mode="rgb+segmentation", render_backend=self.render_backend,
                              sensor_configs={"shader_pack": "default"})
                if self.lazy:
                    attrs["_get_obs_with_sensor_data"] = _obs_without_sensor_data
            else:  # physics only: no cameras, no overlay (dynamics, success and grasp flags are unchanged)
                attrs.update(SUPPORTED_OBS_MODES=_PHYSICS_OBS_MODES, rgb_overlay_mode="none")
                kwargs.update(obs_mode="state_dict", render_backend="none")
            cls = type(f"VlaBench{base.__name__}", (base,), attrs)
            self._sims[env_id] = cls(**kwargs)
        return self._sims[env_id]

    # -- EpisodeEnv -----------------------------------------------------------------------------------------
    def reset(self, episode: EpisodeSpec) -> Observation:
        if episode.task not in TASKS:
            raise VlaBenchError(f"simpler: unknown task {episode.task!r}; tasks are: {', '.join(TASKS)}")
        task = TASKS[episode.task]
        k = episode.init_state.get("episode_id") if isinstance(episode.init_state, dict) else None
        if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < task.layouts:
            raise VlaBenchError(f"simpler: episode {episode.episode_id!r} needs init_state['episode_id'] = an int in "
                                f"0..{task.layouts - 1} for {task.env_id}, got {k!r}")
        import torch

        self._task, self._episode = task, episode
        self._max_steps = episode.max_steps or self.suite.step_limit(task.env_id)
        self._env = self.sim(task.env_id)
        self._clock.advance()
        obs, info = self._env.reset(seed=int(episode.seed), options={"episode_id": torch.tensor([k])})
        self._steps = 0
        self._done = False
        self._success = False
        self._first_success: int | None = None
        self._info = self._flags(info)
        ob = self._observation(obs)
        self._outcome.reset(self._info, ob)
        return ob

    def step(self, action: np.ndarray) -> StepResult:
        if self._episode is None or self._done:
            raise VlaBenchError("simpler: step() called before reset() or after the episode ended")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise ActionError(f"simpler: one action is 7 finite numbers, got shape {np.shape(action)}"
                              + ("" if a.shape != (7,) else " with NaN/inf"))
        self._clock.advance()
        obs, _, _, _, info = self._env.step(a[None])
        self._steps += 1
        flags = self._info = self._flags(info)
        if flags["success"] and self._first_success is None:
            self._first_success = self._steps
        mode = self.suite.success_mode
        at_limit = self._steps >= self._max_steps
        if mode == "early_stop":
            success = flags["success"]
            terminated = success
        elif mode == "any":
            success = at_limit and self._first_success is not None
            terminated = success
        else:  # official: only the flag at the final step counts
            success = at_limit and flags["success"]
            terminated = success
        truncated = at_limit and not terminated
        self._done = terminated or truncated
        self._success = bool(success) if self._done else False
        ob = self._observation(obs)
        self._outcome.step(flags, ob)
        return StepResult(obs=ob, success=self._success, terminated=terminated,
                          truncated=truncated, subtasks_completed=int(self._success), info=dict(flags))

    def summary(self) -> dict[str, Any]:
        f = self._info
        return {
            "subtasks": [SubtaskResult(self._task.env_id, self._success, self._steps)],
            "metrics": {
                "success_final_step": f["success"], "src_on_target_final": f["src_on_target"],
                # ManiSkill's is_src_obj_grasped: both fingers held the source at some step (OR over the episode)
                "grasped": f["is_src_obj_grasped"], "consecutive_grasp": f["consecutive_grasp"],
                "first_success_step": self._first_success, "steps": self._steps,
                **self._outcome.metrics(f, self._success),  # why it failed (suites/simpler/outcome.py)
            },
        }

    def close(self) -> None:
        for env in self._sims.values():
            env.close()
        self._sims.clear()

    # -- helpers --------------------------------------------------------------------------------------------
    @staticmethod
    def _flags(info: dict) -> dict[str, Any]:
        out = {k: bool(info[k][0]) for k in ("success", "src_on_target", "is_src_obj_grasped", "consecutive_grasp")
               if k in info}
        out.setdefault("src_on_target", out.get("success", False))
        out["elapsed_steps"] = int(info["elapsed_steps"][0]) if "elapsed_steps" in info else 0
        return out

    def _observation(self, obs: dict) -> Observation:
        u = self._env.unwrapped
        arm = u.agent.controller.controllers["arm"]
        qpos = obs["agent"]["qpos"][0].cpu().numpy().astype(np.float64)
        ee_base = _pose7(arm.ee_pose_at_base)
        opening = float(np.clip((qpos[6:8].mean() - FINGER_CLOSED) / (FINGER_OPEN - FINGER_CLOSED), 0.0, 1.0))
        images = {}
        if self.lazy:
            images = LazyImages((CAMERA,), self._render, self._clock, "SimplerEnv")
        elif self.render:
            images[CAMERA] = self._frame(obs["sensor_data"])
        state = {"qpos": qpos, "ee_pose_base": ee_base, "ee_pose_world": _pose7(arm.ee_pose),
                 "target_ee_pose_base": _pose7(arm._target_pose)}
        return Observation(
            images=images,
            # EE position + quaternion (w, x, y, z) in the robot base frame, gripper opening (1 open, 0 closed)
            proprio=np.concatenate([ee_base, [opening]]),
            instruction=self._task.instruction, state=state, subtask=self._task.env_id, subtask_index=0,
            step=self._steps, privileged=self._privileged(u, state) if self.config.privileged else None,
        )

    def _frame(self, sensor_data: dict) -> np.ndarray:
        rgb = sensor_data[CAMERA]["rgb"][0].cpu().numpy()
        if self.config.image_size:
            import cv2

            s = self.config.image_size
            rgb = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(rgb, dtype=np.uint8)

    def _render(self, camera: str) -> np.ndarray:
        # ManiSkill's own sensor path, green-screen overlay included, on the state the last step left
        return self._frame(self._env.unwrapped._get_obs_sensor_data())

    def _privileged(self, u, state: dict) -> dict[str, Any]:
        src, tgt = u.objs[u.source_obj_name], u.objs[u.target_obj_name]
        return {
            "task": self._task.env_id, "scene": self._task.scene,
            "source_name": u.source_obj_name, "target_name": u.target_obj_name,
            "source_pose": _pose7(src.pose), "target_pose": _pose7(tgt.pose),  # world, p + q (w, x, y, z)
            "source_bbox": u.episode_source_obj_bbox_world.cpu().numpy().astype(np.float64),
            "target_bbox": u.episode_target_obj_bbox_world.cpu().numpy().astype(np.float64),
            # bbox extents in the object's own frame (model database bbox x scale)
            "source_size": u.episode_model_bbox_sizes[u.source_obj_name].cpu().numpy().astype(np.float64),
            "target_size": u.episode_model_bbox_sizes[u.target_obj_name].cpu().numpy().astype(np.float64),
            "base_pose": _pose7(u.agent.robot.pose),
            "tcp_pose": state["ee_pose_world"], "tcp_pose_base": state["ee_pose_base"],
            "target_tcp_pose_base": state["target_ee_pose_base"],
            "gripper_qpos": state["qpos"][6:8].copy(),
            "is_grasped": bool(u.agent.is_grasping(src)[0]),
            "src_on_target": self._info["src_on_target"],
        }
