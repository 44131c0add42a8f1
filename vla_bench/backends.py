"""Where episodes run: in this process, in N local worker processes, or on a Ray cluster (``ray_backend``).

A worker process builds the policy, then the suite's env (once), and runs episodes sent to it. A worker
that dies (segfault, os._exit, OOM kill) loses only its in-flight episode: the backend reports it as an
error with the exit reason, retries it once on a fresh worker, and goes on. Backends only report results;
the driver (``runner.evaluate``) is the only writer of the run.
"""
from __future__ import annotations

import signal
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Protocol

from vla_bench.episode import Job, Worker, retryable
from vla_bench.types import EpisodeResult, EpisodeSpec, VlaBenchError

# --------------------------------------------------------------------------------------------- backends

OnResult = Callable[[EpisodeResult], None]
OnReady = Callable[[dict[str, Any]], None]


class Backend(Protocol):
    """Runs episodes somewhere and reports each result (every attempt) through ``on_result``, and each
    worker's policy as built (``Worker.policy_config``) through ``on_ready``."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None) -> None: ...


class InProcessBackend:
    """Runs episodes in the calling process (debugging, profiling; no crash isolation, no timeout)."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None) -> None:
        if job.episode_timeout:
            raise VlaBenchError("--episode-timeout needs worker processes (--workers 1 or more): an episode "
                                "running in the driver's own process cannot be stopped safely")
        worker = Worker(job)
        if on_ready:
            on_ready(worker.policy_config())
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


def _die_with_parent() -> None:
    """Linux: the kernel kills this worker when the driver dies (even by kill -9), so no worker or hung
    policy outlives its run."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def _worker_main(job: Job, conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C and stops workers itself
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent()
    try:
        worker = Worker(job)
    except BaseException as exc:
        msg = str(exc) if isinstance(exc, VlaBenchError) else f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        conn.send(("init_error", msg))
        return
    try:
        conn.send(("ready", worker.policy_config()))
        while True:
            item = conn.recv()
            if item is None:
                break
            spec_dict, attempt = item
            result = worker.run(EpisodeSpec.from_dict(spec_dict), attempt)
            conn.send(("result", result.to_dict()))
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass  # the driver went away: nothing to report to
    finally:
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

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None) -> None:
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
                                    if on_ready:
                                        on_ready(payload)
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
