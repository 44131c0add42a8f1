"""One LIBERO episode env per worker: rebuilds the task scene only when the task changes.

Episode k is trial k of the published loop (UD-VLA / OpenVLA / openpi: one env per task, ``seed`` once,
then per trial ``reset``, ``set_init_state(init_states[k])``), 10 no-op wait steps, then at most
``max_steps`` policy actions; the first step where LIBERO's goal check holds ends the episode with success.
``reset`` places the fixture bodies from NumPy's global RNG and the init state does not restore them, so
before each reset we put back the RNG state (and LIBERO's property-sampler count) that the published loop
has before its reset k (``replay.py``): the layout is a function of (task, seed, k) alone, whichever worker
runs the episode, in whatever order, whatever the policy draws from ``numpy.random``. Images are the robosuite
frames with both axes reversed (the 180-degree flip the published evaluations feed their policies), rendered
only when read: an observation's ``images`` is a ``LazyImages`` drawing the MuJoCo state robosuite sampled its
cameras at, readable until the next reset/step (``_SnapshotCamera``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vla_bench.suite import EnvConfig
from vla_bench.types import (ActionError, ActionSpec, EpisodeSpec, FrameClock, LazyImages, Observation, StepResult,
                             SubtaskResult, VlaBenchError)
from vla_bench.suites.libero import protocol as P
from vla_bench.suites.libero import replay as R
from vla_bench.suites.libero import tasks as T
from vla_bench.suites.libero.outcome import GoalOutcome
from vla_bench.suites.libero.runtime import import_libero_envs

ACTION_SPEC = ActionSpec(
    dim=7,
    low=(-1.0,) * 7,
    high=(1.0,) * 7,
    mode="relative",
    names=("dx", "dy", "dz", "drx", "dry", "drz", "gripper"),
    gripper_index=6,
    gripper_convention="-1 open, +1 close (only the sign is used: each step moves the finger command 0.25 of the "
    "full stroke that way; 0 keeps the command where it is)",
    binary_gripper=True,
    gripper_open=-1.0,
    frame="world frame end-effector delta (OSC_POSE): translation x0.05 m, axis-angle rotation x0.5 rad per "
    "unit, each clipped to [-1, 1] by the controller",
)
ROBOT_STATE_KEYS = (
    "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_gripper_qvel",
    "robot0_joint_pos", "robot0_joint_vel", "robot0_joint_pos_cos", "robot0_joint_pos_sin",
)


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's formula on an (x, y, z, w) quaternion, without sign canonicalisation (as openpi)."""
    quat = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(w) / den


def proprio_from_obs(raw: dict[str, Any]) -> np.ndarray:
    return np.concatenate(
        [raw["robot0_eef_pos"], quat2axisangle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]]
    ).astype(np.float64)


def flip_image(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img[::-1, ::-1])


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image  # bilinear, as openpi's resize_with_pad on square frames

    return np.asarray(Image.fromarray(img).resize((size, size), resample=Image.BILINEAR))


class _DataView:
    """Stands in for robosuite's ``MjData`` wrapper in its render context: the renderer reads only ``_data``."""

    __slots__ = ("_data",)

    def __init__(self, data):
        self._data = data


class _SnapshotCamera:
    """A camera sensor that renders nothing when robosuite samples it: it copies the MuJoCo state of that
    moment (``mj_copyData``, ~30 us) and returns a blank frame. ``render()`` later draws that state with the
    camera's own robosuite sensor. robosuite samples its camera observables at the first physics substep of a
    control step, not at its end, so a frame drawn from the state after ``step()`` would differ; drawing the
    copy gives the pixels robosuite's observation would have held, and the live physics is never touched."""

    def __init__(self, sim, observable):
        import mujoco

        self._mujoco, self._sim, self._obs = mujoco, sim, observable
        real = observable._sensor
        self.real = real.real if isinstance(real, _SnapshotCamera) else real
        self.shape = tuple(observable._data_shape)
        self._snap = mujoco.MjData(sim.model._model)
        self.taken = False

    def __call__(self, obs_cache):
        self._mujoco.mj_copyData(self._snap, self._sim.model._model, self._sim.data._data)
        self.taken = True
        return np.zeros(self.shape, dtype=np.uint8)

    def render(self) -> np.ndarray:
        if not self.taken:
            raise VlaBenchError("libero: no camera sample has been taken yet (reset the env first)")
        ctx = self._sim._render_context_offscreen
        live, ctx.data = ctx.data, _DataView(self._snap)
        try:
            obs = self._obs
            return np.array(obs._filter(obs._corrupter(self.real({}))))
        finally:
            ctx.data = live


class LiberoEnv:
    """The harness env. ``config.cameras`` picks among ``agentview``/``wrist`` (None = both, () = none,
    which builds the scene without any GL context); ``config.image_size`` resizes the official render
    (policy-side preprocessing, like openpi's 256 -> 224)."""

    action_spec = ACTION_SPEC

    def __init__(self, suite, config: EnvConfig, lazy: bool = True):
        self._opts = suite.options()
        self._outcome = GoalOutcome()  # why an episode failed (suites/libero/outcome.py)
        self.render_size = int(self._opts["image_size"])
        cams = tuple(P.CAMERAS) if config.cameras is None else tuple(config.cameras)
        aliases = {**{k: k for k in P.CAMERAS}, **{v: k for k, v in P.CAMERAS.items()}}
        unknown = [c for c in cams if c not in aliases]
        if unknown:
            raise VlaBenchError(
                f"libero: unknown camera(s) {unknown}; choose from {list(P.CAMERAS)} "
                f"(robosuite names {list(P.CAMERAS.values())} work too)"
            )
        self.cameras = tuple(dict.fromkeys(aliases[c] for c in cams))
        if config.depth:
            raise VlaBenchError("libero: depth images are not part of the protocol and not supported yet")
        size = config.image_size
        if size is not None and (not isinstance(size, int) or not 16 <= size <= 1024):
            raise VlaBenchError(f"libero: EnvConfig.image_size must be an integer in 16..1024, got {size!r}")
        self.out_size = size or self.render_size
        self.privileged = bool(config.privileged)
        # lazy=False renders every camera inside every env.step, as upstream's loop does (benchmarks, tests)
        self.lazy = bool(lazy) and bool(self.cameras)
        self._clock = FrameClock()
        self._envs_mod, _ = import_libero_envs()
        self._env = None
        self._key: tuple[str, int] | None = None
        self._spec: EpisodeSpec | None = None
        self._steps = 0
        self._done = False
        self._success = False
        self._success_step: int | None = None

    # -- building -------------------------------------------------------------------------------
    def _build(self, split: str, task_id: int) -> None:
        self.close()
        info = T.task(split, task_id)
        kwargs = dict(
            bddl_file_name=str(info.bddl_file),
            camera_names=[P.CAMERAS[c] for c in self.cameras] or ["agentview"],
            camera_heights=self.render_size,
            camera_widths=self.render_size,
            control_freq=P.CONTROL_HZ,
            controller=P.CONTROLLER,
            hard_reset=self._opts["hard_reset"],
        )
        if self.cameras:
            env = self._envs_mod.OffScreenRenderEnv(**kwargs)
        else:  # physics only: no camera observables and no GL context at all
            from libero.libero.envs.env_wrapper import ControlEnv

            env = ControlEnv(**kwargs, use_camera_obs=False, has_offscreen_renderer=False)
        self._env, self._key = env, (split, task_id)
        # One copy of the task's open/close/turn-on samplers; every hard reset appends another (see replay.py).
        self._property_samplers = list(env.env.object_property_initializers)

    def _install_snapshot_cameras(self) -> None:
        """Frames rendered when read: each camera sensor becomes a ``_SnapshotCamera``, so ``env.step`` renders
        nothing and an observation's images are drawn on first read (``LazyImages``). Nobody reads the frames of
        set_init_state and the wait steps, so those are never drawn either. The sampling schedule is untouched.
        Installed after every ``reset()``: a hard reset rebuilds the sim and its sensors."""
        inner = self._env.env
        self._cams: dict[str, _SnapshotCamera] = {}
        for cam in self.cameras:
            obs = inner._observables[f"{P.CAMERAS[cam]}_image"]
            snap = _SnapshotCamera(inner.sim, obs)
            snap.__modality__ = obs.modality  # what robosuite's @sensor decorator sets
            # Set directly: modify_observable() would call the sensor once to validate it, i.e. render.
            obs._sensor = snap
            self._cams[cam] = snap

    def _render(self, cam: str) -> np.ndarray:
        img = flip_image(self._cams[cam].render())
        return _resize(img, self.out_size) if self.out_size != self.render_size else img

    # -- episode --------------------------------------------------------------------------------
    def _check_spec(self, spec: EpisodeSpec) -> tuple[str, int, int]:
        if spec.suite != "libero":
            raise VlaBenchError(f"libero env got an episode of suite {spec.suite!r}")
        if spec.split not in P.SPLITS:
            raise VlaBenchError(f"libero: unknown split {spec.split!r}; choose one of: {', '.join(P.SPLITS)}")
        init = spec.init_state or {}
        task_id, k = init.get("task_id"), init.get("init_state_index")
        for name, val in (("task_id", task_id), ("init_state_index", k)):
            if not isinstance(val, int) or isinstance(val, bool):
                raise VlaBenchError(f"libero episode {spec.episode_id}: init_state[{name!r}] must be an integer, got {val!r}")
        T.task(spec.split, task_id)  # raises on a bad task id
        n = len(T.init_states(spec.split, task_id))
        if not 0 <= k < n:
            raise VlaBenchError(
                f"libero episode {spec.episode_id}: init_state_index {k} out of range; "
                f"{spec.split} task {task_id} has init states 0..{n - 1}"
            )
        if spec.max_steps <= 0:
            raise VlaBenchError(f"libero episode {spec.episode_id}: max_steps must be positive, got {spec.max_steps}")
        return spec.split, task_id, k

    def reset(self, episode: EpisodeSpec) -> Observation:
        split, task_id, k = self._check_spec(episode)
        if self._key != (split, task_id):
            self._build(split, task_id)
        env = self._env
        self._clock.advance()
        self._reset_as_trial(split, task_id, k, episode.seed)
        if self.lazy:  # after reset(): a hard reset builds a new sim with new camera sensors
            self._install_snapshot_cameras()
        env.set_init_state(T.init_states(split, task_id)[k])
        for i in range(P.NUM_WAIT_STEPS):
            raw, _, _, _ = env.step(list(P.DUMMY_ACTION))
        self._spec, self._steps, self._done, self._success, self._success_step = episode, 0, False, False, None
        self._outcome.reset(env.env, raw)
        return self._observation(raw)

    def _reset_as_trial(self, split: str, task_id: int, k: int, seed: int) -> None:
        """``reset()`` as the published loop's reset before trial k: same RNG state, same property-sampler count.

        Leaves the global RNG where the published loop has it after reset k (the env draws nothing more
        until the next reset), so a policy sees the same numpy.random stream at the start of episode k."""
        hard = self._opts["hard_reset"]
        plan = R.plan_for(split, task_id, seed, hard)
        inner = self._env.env
        # In a W-process loop (udvla-ddp4) trial k is the (k // W + 1)-th reset of its process's env.
        j = k // int(self._opts.get("world_size", 1))
        for _ in range(2):
            inner.object_property_initializers = self._property_samplers * int(plan.loads[j])
            np.random.set_state(plan.state(j))
            self._env.reset()
            if not hard:
                return  # soft reset (deviation): model carry-over between episodes is not replayed
            per = len(self._property_samplers)
            loads_after = len(inner.object_property_initializers) // per if per else 0
            if plan.matches(j + 1, np.random.get_state()) and loads_after == plan.loads[j + 1]:
                return
            if plan.method == "official":
                break
            # The fast replay disagreed with a real reset: recompute by running the published loop itself.
            plan = R.plan_for(split, task_id, seed, hard, method="official", refresh=True)
        raise VlaBenchError(
            f"libero {split} task {task_id} trial {k}: reset() drew from the RNG differently from the published "
            "loop's replay; the fixture layout would not be the official one"
        )

    def step(self, action: np.ndarray) -> StepResult:
        if self._spec is None:
            raise VlaBenchError("libero: step() called before reset()")
        if self._done:
            raise VlaBenchError("libero: step() called after the episode ended; call reset() first")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ActionError(f"libero: an action must be 7 finite floats, got shape {a.shape}")
        self._clock.advance()
        raw, reward, done, _ = self._env.step(a)
        self._steps += 1
        success = bool(done)  # LIBERO sets done = check_success(); robosuite's own horizon (1000) is never reached
        truncated = not success and self._steps >= self._spec.max_steps
        self._done = success or truncated
        if success:
            self._success, self._success_step = True, self._steps
        self._outcome.step(self._env.env, raw, ended=self._done)
        return StepResult(
            obs=self._observation(raw), success=success, terminated=success, truncated=truncated,
            subtasks_completed=int(success), info={"reward": float(reward)},
        )

    def summary(self) -> dict[str, Any]:
        spec = self._spec
        return {
            "subtasks": [SubtaskResult(spec.task, self._success, self._steps)] if spec else [],
            "metrics": {"steps_to_success": self._success_step,
                        **(self._outcome.metrics(self._env.env, self._success) if spec else {})},
        }

    def close(self) -> None:
        if self._env is not None:
            try:
                self._env.close()
            finally:
                self._env, self._key = None, None

    # -- observation ----------------------------------------------------------------------------
    def _observation(self, raw: dict[str, Any]) -> Observation:
        if self.lazy:
            images = LazyImages(self.cameras, self._render, self._clock, "LIBERO")
        else:
            images = {}
            for cam in self.cameras:
                img = flip_image(raw[f"{P.CAMERAS[cam]}_image"])
                images[cam] = _resize(img, self.out_size) if self.out_size != self.render_size else img
        return Observation(
            images=images,
            proprio=proprio_from_obs(raw),
            instruction=self._spec.instructions[0] if self._spec else "",
            state=self._state(raw),
            subtask=self._spec.task if self._spec else None,
            step=self._steps,
            privileged=self._privileged() if self.privileged else None,
        )

    @staticmethod
    def _state(raw: dict[str, Any]) -> dict[str, np.ndarray]:
        state = {k: np.array(raw[k], dtype=np.float64) for k in ROBOT_STATE_KEYS if k in raw}
        if "object-state" in raw:  # robosuite's concatenated object observables (pos, quat, to-eef of each object)
            state["object_state"] = np.array(raw["object-state"], dtype=np.float64)
        return state

    def _privileged(self) -> dict[str, Any]:
        """Ground truth for scripted experts. Quaternions are (x, y, z, w), like robosuite's observations."""
        from vla_bench.suites.libero.privileged import privileged_state

        return privileged_state(self._env.env)
