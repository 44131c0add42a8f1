"""The rollout loop, the worker pool behind a small Backend interface, and the `evaluate` driver.

A worker process builds the policy, then the suite's env (once), and runs episodes sent to it. A worker
that dies (segfault, os._exit, OOM kill) loses only its in-flight episode: the driver records it as an error
with the exit reason, retries it once on a fresh worker, and goes on. The driver is the only writer of the
run's results (see store.py), so resuming never duplicates an episode.
"""
from __future__ import annotations

import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from vla_bench import registry
from vla_bench.policy import policy_config
from vla_bench.suite import EnvConfig, check_split
from vla_bench.types import ActionError, EpisodeResult, EpisodeSpec, VlaBenchError


@dataclass(frozen=True)
class Job:
    """Everything a worker needs to rebuild the suite, env and policy on its own (picklable)."""

    suite: str
    suite_options: dict[str, Any]
    policy: str
    policy_options: dict[str, Any]
    reset_policy_each_subtask: bool = False
    video_dir: str | None = None
    video_fps: int = 30
    image_size: int | None = None
    max_attempts: int = 2
    episode_timeout: float | None = None


# --------------------------------------------------------------------------------------------- episode loop

def run_episode(env, policy, spec: EpisodeSpec, job: Job, attempt: int = 1) -> EpisodeResult:
    """Roll out one episode; never raises for policy/simulator errors (they become ``result.error``)."""
    t0 = time.perf_counter()
    steps, res, frames = 0, None, []
    action_spec = env.action_spec
    try:
        obs = env.reset(spec)
        policy.reset(spec, action_spec)
        if job.video_dir:
            _grab(frames, obs)
        while True:
            obs.step = steps
            chunk = action_spec.validate(policy.act(obs))
            for a in chunk:
                res = env.step(a)
                steps += 1
                obs = res.obs
                if job.video_dir:
                    _grab(frames, obs)
                if res.done or res.subtask_changed:
                    break
            if res.done:
                break
            if res.subtask_changed and job.reset_policy_each_subtask:
                policy.reset(spec, action_spec)
        summary = env.summary() if hasattr(env, "summary") else {}
        result = EpisodeResult(
            episode_id=spec.episode_id, index=spec.index, task=spec.task, success=bool(res.success),
            subtasks_completed=int(res.subtasks_completed), steps=steps, attempt=attempt,
            subtasks=list(summary.get("subtasks", [])), metrics=dict(summary.get("metrics", {})),
        )
    except Exception as exc:  # the episode fails with its reason; the run goes on
        where = "action" if isinstance(exc, ActionError) else "episode"
        tb = traceback.extract_tb(exc.__traceback__)
        loc = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        result = EpisodeResult(
            episode_id=spec.episode_id, index=spec.index, task=spec.task, success=False,
            subtasks_completed=int(res.subtasks_completed) if res is not None else 0, steps=steps,
            attempt=attempt, error=f"{type(exc).__name__}: {exc}{loc}",
            metrics={"error_kind": where},
        )
    result.wall_time = time.perf_counter() - t0
    if job.video_dir and frames:
        result.video = _write_video(frames, Path(job.video_dir), spec.episode_id, job.video_fps)
    return result


def _grab(frames: list, obs) -> None:
    if obs.images:
        imgs = [np.asarray(v) for v in obs.images.values()]
        h = max(i.shape[0] for i in imgs)
        padded = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0))) for i in imgs]
        frames.append(np.concatenate(padded, axis=1))


def _write_video(frames, folder: Path, name: str, fps: int) -> str | None:
    import imageio.v2 as imageio

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.mp4"
    try:
        frames = [np.pad(f, ((0, f.shape[0] % 2), (0, f.shape[1] % 2), (0, 0))) for f in frames]
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    except Exception as exc:  # a broken video writer must not fail the episode
        print(f"warning: could not write video {path}: {exc}")
        return None
    return str(path)


def retryable(result: EpisodeResult, max_attempts: int) -> bool:
    return (result.error is not None and result.metrics.get("error_kind") != "action"
            and result.attempt < max_attempts)


class Worker:
    """One process's suite, env and policy. Policy first: it decides cameras and privileged access."""

    def __init__(self, job: Job):
        self.job = job
        self.suite = registry.make_suite(job.suite, **job.suite_options)
        self.policy = registry.make_policy(job.policy, **job.policy_options)
        cameras = getattr(self.policy, "cameras", None)
        if job.video_dir and cameras == ():
            cameras = None  # a video needs pixels even when the policy does not
        self.env_config = EnvConfig(cameras=cameras,
                                    image_size=job.image_size or getattr(self.policy, "image_size", None),
                                    privileged=bool(getattr(self.policy, "privileged", False)))
        self.env = self.suite.make_env(self.env_config)

    def run(self, spec: EpisodeSpec, attempt: int) -> EpisodeResult:
        return run_episode(self.env, self.policy, spec, self.job, attempt)

    def close(self) -> None:
        for obj in (self.env, self.policy):
            try:
                getattr(obj, "close", lambda: None)()
            except Exception:
                pass


# --------------------------------------------------------------------------------------------- backends

OnResult = Callable[[EpisodeResult], None]


class Backend(Protocol):
    """Runs episodes somewhere and reports each result (every attempt) through ``on_result``."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult) -> None: ...


class InProcessBackend:
    """Runs episodes in the calling process (debugging, profiling; no crash isolation)."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult) -> None:
        worker = Worker(job)
        try:
            queue = deque((s, 1) for s in episodes)
            while queue:
                spec, attempt = queue.popleft()
                result = worker.run(spec, attempt)
                on_result(result)
                if retryable(result, job.max_attempts):
                    queue.append((spec, attempt + 1))
        finally:
            worker.close()


def _worker_main(job: Job, conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C and stops workers itself
    try:
        worker = Worker(job)
    except BaseException as exc:
        msg = str(exc) if isinstance(exc, VlaBenchError) else f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        conn.send(("init_error", msg))
        return
    conn.send(("ready", None))
    while True:
        try:
            item = conn.recv()
        except EOFError:
            break
        if item is None:
            break
        spec_dict, attempt = item
        result = worker.run(EpisodeSpec.from_dict(spec_dict), attempt)
        conn.send(("result", result.to_dict()))
    worker.close()


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "worker process vanished"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"worker process killed by {name}"
    return f"worker process exited with code {code}"


@dataclass
class _Slot:
    proc: Any
    conn: Any
    ready: bool = False
    current: tuple[EpisodeSpec, int] | None = None
    started: float = 0.0


class LocalBackend:
    """N worker processes on this machine (spawned, so simulators never inherit a forked state)."""

    def __init__(self, workers: int = 1, max_worker_restarts: int = 20):
        if workers < 1:
            raise VlaBenchError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.max_worker_restarts = max_worker_restarts

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult) -> None:
        import multiprocessing as mp
        from multiprocessing.connection import wait

        ctx = mp.get_context("spawn")
        queue = deque((s, 1) for s in episodes)
        slots: list[_Slot] = []
        restarts = 0

        def spawn() -> _Slot:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(job, child), daemon=True)
            proc.start()
            child.close()
            return _Slot(proc, parent)

        def finish(slot: _Slot, result: EpisodeResult) -> None:
            spec, attempt = slot.current
            slot.current = None
            on_result(result)
            if retryable(result, job.max_attempts):
                queue.appendleft((spec, attempt + 1))

        try:
            slots = [spawn() for _ in range(min(self.workers, len(queue)))]
            while queue or any(s.current for s in slots):
                for s in slots:
                    if s.ready and s.current is None and queue:
                        s.current = queue.popleft()
                        s.started = time.monotonic()
                        s.conn.send((s.current[0].to_dict(), s.current[1]))
                ready = wait([s.conn for s in slots] + [s.proc.sentinel for s in slots], timeout=1.0)
                for s in list(slots):
                    dead = False
                    if s.conn in ready or s.proc.sentinel in ready:
                        try:
                            while s.conn.poll():
                                kind, payload = s.conn.recv()
                                if kind == "init_error":
                                    raise VlaBenchError(f"could not start a worker:\n{payload}")
                                if kind == "ready":
                                    s.ready = True
                                elif kind == "result":
                                    finish(s, EpisodeResult.from_dict(payload))
                        except (EOFError, OSError):
                            dead = True
                        if not s.proc.is_alive():
                            dead = True
                    timed_out = (job.episode_timeout and s.current is not None
                                 and time.monotonic() - s.started > job.episode_timeout)
                    if timed_out:
                        s.proc.kill()
                        s.proc.join(5)
                        dead = True
                    if not dead:
                        continue
                    s.proc.join(5)
                    reason = (f"episode timed out after {job.episode_timeout:g} s" if timed_out
                              else _exit_reason(s.proc.exitcode))
                    if s.current is not None:
                        spec, attempt = s.current
                        finish(s, EpisodeResult(episode_id=spec.episode_id, index=spec.index, task=spec.task,
                                                success=False, attempt=attempt,
                                                error=f"WorkerCrash: {reason} while running this episode",
                                                metrics={"error_kind": "crash"},
                                                wall_time=time.monotonic() - s.started))
                    elif not s.ready:
                        raise VlaBenchError(f"a worker died while starting up ({reason})")
                    slots.remove(s)
                    s.conn.close()
                    if queue and len(slots) < self.workers:
                        restarts += 1
                        if restarts > self.max_worker_restarts:
                            raise VlaBenchError(f"workers died {restarts} times; giving up (last: {reason})")
                        slots.append(spawn())
        finally:
            for s in slots:
                try:
                    s.conn.send(None)
                except (OSError, BrokenPipeError):
                    pass
            for s in slots:
                s.proc.join(10)
                if s.proc.is_alive():
                    s.proc.kill()
                    s.proc.join(2)


def make_backend(name: str, workers: int) -> Backend:
    if name == "local":
        return InProcessBackend() if workers == 0 else LocalBackend(workers)
    if name == "ray":
        try:
            from vla_bench.ray_backend import RayBackend
        except ImportError as exc:
            raise VlaBenchError(f"the ray backend is not available: {exc}. Install ray (`pip install ray`).") from exc
        return RayBackend(workers)
    raise VlaBenchError(f"unknown backend {name!r}; choose 'local' or 'ray'")


# --------------------------------------------------------------------------------------------- driver

@dataclass
class EvalConfig:
    suite: str
    policy: str
    split: str | None = None
    suite_options: dict[str, Any] = field(default_factory=dict)
    policy_options: dict[str, Any] = field(default_factory=dict)
    episodes: int | None = None
    episodes_per_task: int | None = None
    tasks: list[str] | None = None
    workers: int = 1
    backend: str = "local"
    run_name: str | None = None
    results_dir: str = "results"
    video: bool = False
    retry_errors: bool = False
    episode_timeout: float | None = None
    progress: bool = True
    label: str | None = None


def select_episodes(suite, split: str, episodes: int | None = None, episodes_per_task: int | None = None,
                    tasks: Iterable[str] | None = None) -> list[EpisodeSpec]:
    """The official episode list of a split, narrowed to tasks, the first N per task, then the first N."""
    eps = suite.episodes(split)
    if tasks:
        known = set(suite.tasks(split))
        unknown = [t for t in tasks if t not in known]
        if unknown:
            raise VlaBenchError(
                f"unknown task(s) {', '.join(unknown)} in {suite.name}/{split}; known tasks: {', '.join(sorted(known))}"
            )
        wanted = set(tasks)
        eps = [e for e in eps if e.task in wanted]
    if episodes_per_task is not None:
        if episodes_per_task < 1:
            raise VlaBenchError(f"--episodes-per-task must be >= 1, got {episodes_per_task}")
        seen: dict[str, int] = {}
        keep = []
        for e in eps:
            if seen.get(e.task, 0) < episodes_per_task:
                keep.append(e)
                seen[e.task] = seen.get(e.task, 0) + 1
        eps = keep
    if episodes is not None:
        if episodes < 1:
            raise VlaBenchError(f"--episodes must be >= 1, got {episodes}")
        eps = eps[:episodes]
    return eps


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text).strip("-")


def prepare(cfg: EvalConfig):
    """Validate the config and build the manifest without running anything (cheap, no simulator)."""
    from vla_bench.store import package_versions, session_info

    suite = registry.make_suite(cfg.suite, **cfg.suite_options)
    split = check_split(suite, cfg.split)
    episodes = select_episodes(suite, split, cfg.episodes, cfg.episodes_per_task, cfg.tasks)
    protocol = suite.protocol(split)
    registry.check_options("policy", cfg.policy, cfg.policy_options)
    policy_cfg = {"name": cfg.policy, "options": cfg.policy_options}
    manifest = {
        "suite": suite.name, "suite_ref": cfg.suite, "split": split, "suite_options": suite.options(),
        "policy": cfg.policy, "policy_config": policy_cfg,
        "protocol": protocol.to_dict(), "protocol_fingerprint": protocol.fingerprint(),
        "deviations": list(protocol.deviations), "asset_checksums": dict(protocol.asset_checksums),
        "seeds": {e.episode_id: e.seed for e in episodes[:2000]},
        "episodes_requested": len(episodes),
        "selection": {"episodes": cfg.episodes, "episodes_per_task": cfg.episodes_per_task, "tasks": cfg.tasks},
        "packages": package_versions(), "sessions": [session_info()],
    }
    if cfg.label:
        manifest["label"] = cfg.label
    name = cfg.run_name or _slug(f"{suite.name}-{split}-{cfg.policy}")
    return suite, split, episodes, protocol, manifest, Path(cfg.results_dir) / name


def evaluate(cfg: EvalConfig, backend: Backend | None = None) -> Path:
    """Run (or resume) an evaluation; returns the run directory. Finished episodes are never rerun."""
    from vla_bench.store import RunStore, final_results

    suite, split, episodes, protocol, manifest, run_dir = prepare(cfg)
    store = RunStore.open(run_dir, manifest)
    try:
        job = Job(suite=cfg.suite, suite_options=cfg.suite_options, policy=cfg.policy,
                  policy_options=cfg.policy_options,
                  reset_policy_each_subtask=bool(protocol.constants.get("reset_policy_each_subtask")),
                  video_dir=str(run_dir / "videos") if cfg.video else None,
                  video_fps=int(protocol.constants.get("control_hz", 30) or 30),
                  episode_timeout=cfg.episode_timeout)
        done = {}
        for r in final_results(store.records()):
            if r.error is None or not (cfg.retry_errors or retryable(r, job.max_attempts)):
                done[r.episode_id] = r
        todo = [e for e in episodes if e.episode_id not in done]
        progress = _Progress(len(episodes), len(episodes) - len(todo),
                             [done[e.episode_id] for e in episodes if e.episode_id in done], cfg.progress,
                             suite.name)
        backend = backend or make_backend(cfg.backend, cfg.workers)

        def on_result(result: EpisodeResult) -> None:
            store.append(result)
            progress.update(result, final=not retryable(result, job.max_attempts))

        if todo:
            backend.run(job, todo, on_result)
        progress.close()
    finally:
        store.close()
    return run_dir


class _Progress:
    """tqdm bar with elapsed time, ETA, the running success rate (and average length for chains)."""

    def __init__(self, total: int, already: int, prior: list[EpisodeResult], enabled: bool, suite: str):
        self.results = list(prior)
        self.errors = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=already, desc=f"{suite}", unit="ep", dynamic_ncols=True,
                            smoothing=0.1)

    def update(self, result: EpisodeResult, final: bool) -> None:
        if result.error:
            self.errors += 1
            msg = f"episode {result.episode_id} attempt {result.attempt}: {result.error}"
            (self.bar.write if self.bar else print)(("retrying " if not final else "error in ") + msg)
        if not final:
            return
        self.results.append(result)
        if self.bar:
            n = len(self.results)
            sr = sum(r.success for r in self.results) / n
            post = {"success": f"{sr:.1%}"}
            if any(r.subtasks for r in self.results):
                post["avg_len"] = f"{sum(r.subtasks_completed for r in self.results) / n:.2f}"
            if self.errors:
                post["errors"] = self.errors
            self.bar.set_postfix(post)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar:
            self.bar.close()
