"""The episode loop: one rollout of a policy in a suite's env, with observers (e.g. the video writer).

A ``Worker`` is one process's suite, env and policy; the backends (``backends.py``) decide where workers
run. ``run_episode`` never raises for policy or simulator errors: they become ``EpisodeResult.error``.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vla_bench import registry
from vla_bench.policy import Session, as_policy, describe
from vla_bench.suite import EnvConfig
from vla_bench.types import ActionError, EpisodeResult, EpisodeSpec, ErrorKind, Observation, StepResult


@dataclass(frozen=True)
class Job:
    """Everything a worker needs to rebuild the suite, env and policy on its own (picklable).

    ``video_fps`` and ``reset_policy_each_subtask`` come from the protocol's typed fields."""

    suite: str
    suite_options: dict[str, Any]
    policy: str
    policy_options: dict[str, Any]
    reset_policy_each_subtask: bool = False
    video_dir: str | None = None
    video_fps: float = 30.0
    image_size: int | None = None
    max_attempts: int = 2
    episode_timeout: float | None = None
    # Served policy: ``policy_workers`` services batch the requests of all env workers; the local backend
    # sets the socket addresses (worker i talks to service i mod n).
    policy_workers: int = 0
    service_addresses: tuple[str, ...] = ()
    service_authkey: bytes = b""
    max_batch: int = 8
    max_wait_ms: float = 20.0
    policy_python: str | None = None  # the services' interpreter (--policy-python); None: this one
    # Observers built in each worker: ("module:Factory", keyword arguments) pairs (e.g. the dataset recorder).
    observers: tuple[tuple[str, dict[str, Any]], ...] = ()


class EpisodeObserver(Protocol):
    """Sees every observation of an episode and its result (video, logging, recording)."""

    def start(self, spec: EpisodeSpec, obs: Observation) -> None: ...

    def step(self, obs: Observation, res: StepResult) -> None: ...

    def end(self, result: EpisodeResult) -> None: ...


class VideoObserver:
    """Writes one mp4 per episode (cameras side by side) at the protocol's control rate."""

    def __init__(self, folder: str | Path, fps: float):
        self.folder, self.fps = Path(folder), float(fps)
        self.frames: list[np.ndarray] = []
        self.name = ""

    def start(self, spec: EpisodeSpec, obs: Observation) -> None:
        self.frames, self.name = [], spec.episode_id
        self._grab(obs)

    def step(self, obs: Observation, res: StepResult) -> None:
        self._grab(obs)

    def end(self, result: EpisodeResult) -> None:
        if self.frames:
            result.video = write_video(self.frames, self.folder, self.name, self.fps)
        self.frames = []

    def _grab(self, obs: Observation) -> None:
        if obs.images:
            imgs = [np.asarray(v) for v in obs.images.values()]
            h = max(i.shape[0] for i in imgs)
            padded = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0))) for i in imgs]
            self.frames.append(np.concatenate(padded, axis=1))


def write_video(frames, folder: Path, name: str, fps: float) -> str | None:
    import imageio.v2 as imageio

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name.replace('/', '_')}.mp4"
    try:
        frames = [np.pad(f, ((0, f.shape[0] % 2), (0, f.shape[1] % 2), (0, 0))) for f in frames]
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    except Exception as exc:  # a broken video writer must not fail the episode
        print(f"warning: could not write video {path}: {exc}")
        return None
    return str(path)


def run_episode(env, policy, spec: EpisodeSpec, job: Job, attempt: int = 1,
                observers: tuple[EpisodeObserver, ...] = ()) -> EpisodeResult:
    """Roll out one episode; never raises for policy/simulator errors (they become ``result.error``).

    The episode's state inside the policy is a ``Session``; the chunk is executed here, step by step, and
    its remainder dropped when a subtask changes, so the policy is asked only when a new chunk is needed."""
    t0 = time.perf_counter()
    steps, res = 0, None
    action_spec = env.action_spec
    policy = as_policy(policy, getattr(policy, "name", "policy"))
    session = None
    try:
        obs = env.reset(spec)
        session = Session.start(spec, action_spec, prefix=f"{os.getpid()}:")
        policy.reset(session)
        for o in observers:
            o.start(spec, obs)
        while True:
            obs.step = steps
            chunk = action_spec.check_range(action_spec.validate(policy.act_batch([session], [obs])[0]))
            for a in chunk:
                for o in observers:
                    if hasattr(o, "act"):  # optional: observers that record the executed actions
                        o.act(a)
                res = env.step(a)
                steps += 1
                obs = res.obs
                for o in observers:
                    o.step(obs, res)
                if res.done or res.subtask_changed:
                    break  # a chunk's remainder is dropped when the subtask changes
            if res.done:
                break
            if res.subtask_changed and job.reset_policy_each_subtask:
                policy.reset(session)
        summary = env.summary()
        result = EpisodeResult(
            episode_id=spec.episode_id, index=spec.index, task=spec.task, success=bool(res.success),
            subtasks_completed=int(res.subtasks_completed), steps=steps, attempt=attempt,
            subtasks=list(summary.get("subtasks", [])), metrics=dict(summary.get("metrics", {})),
        )
    except Exception as exc:  # the episode fails with its reason; the run goes on
        where = ErrorKind.ACTION if isinstance(exc, ActionError) else getattr(exc, "error_kind", ErrorKind.EPISODE)
        if where not in set(ErrorKind):  # another library's attribute of that name
            where = ErrorKind.EPISODE
        tb = traceback.extract_tb(exc.__traceback__)
        loc = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        result = EpisodeResult(
            episode_id=spec.episode_id, index=spec.index, task=spec.task, success=False,
            subtasks_completed=int(res.subtasks_completed) if res is not None else 0, steps=steps,
            attempt=attempt, error=f"{type(exc).__name__}: {exc}{loc}",
            metrics={"error_kind": str(where)},
        )
    if session is not None:
        try:
            policy.end(session)
        except Exception:  # a failing clean-up must not change the episode's result
            pass
    result.wall_time = time.perf_counter() - t0
    for o in observers:
        o.end(result)
    return result


def make_observer(path: str, kwargs: dict[str, Any]) -> EpisodeObserver:
    """An observer from a ``Job.observers`` entry: "module:Factory" called with ``kwargs``."""
    import importlib

    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)(**kwargs)


INFRA_ERRORS = (ErrorKind.SERVICE, ErrorKind.NODE_LOST)  # the machine failed, not the policy: two more tries


def is_lost(result: EpisodeResult) -> bool:
    """An episode lost to the infrastructure (not the policy's fault): reports and stopping rules leave it out."""
    return result.error_kind in INFRA_ERRORS


def retryable(result: EpisodeResult, max_attempts: int) -> bool:
    kind = result.error_kind
    if result.error is None or kind == ErrorKind.ACTION:
        return False
    return result.attempt < max_attempts + (2 if kind in INFRA_ERRORS else 0)


def die_with_parent() -> None:
    """Linux: the kernel kills this worker when the driver dies (even by kill -9), so no worker or hung
    policy outlives its run."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def quiet_stdout() -> None:
    """A worker's fd 1 goes to /dev/null: simulators print to it from C, under the driver's progress bar."""
    try:
        sys.stdout.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)
    except OSError:
        pass


@contextlib.contextmanager
def quiet_fds():
    """Silence fds 1 and 2 while a worker builds its simulator: PyBullet writes its banner ("pybullet build
    time", "argv[0]=") to stderr from C, which tqdm's bar shares. Errors raised meanwhile still reach the
    driver (they are sent, not printed); warnings after start-up go to stderr as usual."""
    saved = []
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):
            saved.append((fd, os.dup(fd)))
            os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass
    try:
        yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


class Worker:
    """One process's suite, env and policy. Policy first: it decides cameras and privileged access."""

    def __init__(self, job: Job, index: int = 0, policy=None):
        self.job = job
        self.suite = registry.make_suite(job.suite, **job.suite_options)
        if policy is not None:  # e.g. the client of a policy service, built by the backend
            self.policy = policy
        else:
            self.policy = as_policy(registry.make_policy(job.policy, **job.policy_options), job.policy)
        cameras = self.policy.cameras
        if (job.video_dir or job.observers) and cameras == ():
            cameras = None  # a video (or a recording) needs pixels even when the policy does not
        self.env_config = EnvConfig(cameras=cameras, image_size=job.image_size or self.policy.image_size,
                                    privileged=bool(self.policy.privileged))
        self.env = self.suite.make_env(self.env_config)
        self.observers: tuple[EpisodeObserver, ...] = (
            (VideoObserver(job.video_dir, job.video_fps),) if job.video_dir else ()) + tuple(
            make_observer(path, kwargs) for path, kwargs in job.observers)

    def policy_config(self) -> dict[str, Any]:
        """The policy as built (what the manifest records), including env-facing overrides."""
        return {**describe(self.policy, self.job.policy), "image_size": self.env_config.image_size,
                "privileged": self.env_config.privileged}

    def run(self, spec: EpisodeSpec, attempt: int) -> EpisodeResult:
        return run_episode(self.env, self.policy, spec, self.job, attempt, self.observers)

    def close(self) -> None:
        for obj in (self.env, self.policy):
            try:
                obj.close()
            except Exception:
                pass
