"""Where episodes run: in this process, in N local worker processes, or on a Ray cluster (``ray_backend``).

A worker process builds the policy, then the suite's env (once), and runs episodes sent to it. A worker
that dies (segfault, os._exit, OOM kill) loses only its in-flight episode: the backend reports it as an
error with the exit reason, retries it once on a fresh worker, and goes on. Backends only report results;
the driver (``runner.evaluate``) is the only writer of the run.
"""
from __future__ import annotations

import os
import signal
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Callable, Protocol

from vla_bench.episode import Job, Worker, die_with_parent, quiet_fds, quiet_stdout, retryable
from vla_bench.types import EpisodeResult, EpisodeSpec, ErrorKind, VlaBenchError

# --------------------------------------------------------------------------------------------- backends

OnResult = Callable[[EpisodeResult], None]
OnReady = Callable[[dict[str, Any]], None]


class Backend(Protocol):
    """Runs episodes somewhere and reports each result (every attempt) through ``on_result``, and each
    worker's policy as built (``Worker.policy_config``) through ``on_ready``."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None, attempts: dict[str, int] | None = None) -> None: ...


class InProcessBackend:
    """Runs episodes in the calling process (debugging, profiling; no crash isolation, no timeout)."""

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None, attempts: dict[str, int] | None = None) -> None:
        if job.policy_workers:
            raise VlaBenchError("--policy-workers needs env worker processes (--workers 1 or more)")
        if job.episode_timeout:
            raise VlaBenchError("--episode-timeout needs worker processes (--workers 1 or more): an episode "
                                "running in the driver's own process cannot be stopped safely")
        worker = Worker(job)
        if on_ready:
            on_ready(worker.policy_config())
        try:
            queue = deque((s, (attempts or {}).get(s.episode_id, 1)) for s in episodes)
            while queue:
                spec, attempt = queue.popleft()
                result = worker.run(spec, attempt)
                on_result(result)
                if retryable(result, job.max_attempts):
                    queue.appendleft((spec, attempt + 1))  # retried at once, as LocalBackend does
        finally:
            worker.close()


def _worker_main(job: Job, conn, index: int = 0) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C and stops workers itself
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent()
    quiet_stdout()
    try:
        policy = None
        if job.service_addresses:
            from vla_bench.service import ServedPolicy

            policy = ServedPolicy(job.service_addresses[index % len(job.service_addresses)], job.service_authkey)
        with quiet_fds():
            worker = Worker(job, index, policy)
    except BaseException as exc:
        from vla_bench.registry import raised_where

        msg = str(exc) if isinstance(exc, VlaBenchError) else raised_where(exc)  # one line; no traceback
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


class _Services:
    """The policy service processes of a run (``Job.service_addresses``), restarted when one dies."""

    def __init__(self, ctx, job: Job):
        self.ctx, self.job = ctx, job
        self.procs: list[Any] = [None] * len(job.service_addresses)
        self.ready: list[Any] = [None] * len(job.service_addresses)
        self.restarts = 0

    def start(self, i: int, on_ready: OnReady | None) -> None:
        from vla_bench.service import ServiceConfig, serve_forever

        job = self.job
        addr = job.service_addresses[i]
        if os.path.exists(addr):
            os.unlink(addr)
        cfg = ServiceConfig(addr, job.service_authkey, job.max_batch, job.max_wait_ms)
        if job.policy_python:  # another interpreter: its own process (never a spawn of this one's sys.path)
            proc, parent = _ExternalService.start(job.policy_python)
            try:
                parent.send((job.policy, job.policy_options, cfg))
            except OSError:
                pass  # it died at once: the recv below reports how
        else:
            parent, child = self.ctx.Pipe()
            proc = self.ctx.Process(target=serve_forever, args=(job.policy, job.policy_options, cfg, child),
                                    daemon=True)
            proc.start()
            child.close()
        if not parent.poll(600):
            proc.kill()
            raise VlaBenchError("the policy service did not start within 600 s")
        try:
            kind, payload = parent.recv()
        except (EOFError, OSError):  # OSError: a reset, when it died before reading what was sent
            proc.join(5)
            raise VlaBenchError(f"the policy service died while starting ({_exit_reason(proc.exitcode)})")
        if kind == "init_error":
            proc.join(5)
            under = f" under --policy-python {job.policy_python}" if job.policy_python else ""
            raise VlaBenchError(f"could not start the policy service{under}: {payload}")
        if on_ready:
            on_ready(payload)
        self.procs[i], self.ready[i] = proc, parent

    def start_all(self, on_ready: OnReady | None) -> None:
        for i in range(len(self.procs)):
            self.start(i, on_ready)

    def sentinels(self) -> list[Any]:
        return [p.sentinel for p in self.procs if p is not None and p.sentinel is not None]

    def check(self, on_ready: OnReady | None, limit: int) -> None:
        """Restart any service that died (its in-flight episodes fail on their workers and are retried)."""
        for i, p in enumerate(self.procs):
            if p is not None and not p.is_alive():
                p.join(1)
                self.restarts += 1
                print(f"policy service {i} died ({_exit_reason(p.exitcode).replace('worker', 'service')}); "
                      "restarting it", file=sys.stderr)
                if self.restarts > limit:
                    raise VlaBenchError(f"the policy service died {self.restarts} times; giving up")
                self.start(i, on_ready)

    def stop(self) -> None:
        for p, r in zip(self.procs, self.ready):
            if r is not None:
                try:
                    r.send(None)
                except (OSError, BrokenPipeError):
                    pass
        for p in self.procs:
            if p is not None:
                p.join(10)
                if p.is_alive():
                    p.kill()


class _ExternalService:
    """A policy service under ``--policy-python``: a subprocess of that interpreter (only the core and the
    policy are imported there) with the multiprocessing.Process surface ``_Services`` uses. Its control
    connection is one end of a socketpair it inherits; the env workers reach it over its Unix socket."""

    def __init__(self, popen):
        self.popen = popen
        try:  # readable when it exits (Linux >= 5.3); without it, check() still sees a death within 1 s
            self.sentinel = os.pidfd_open(popen.pid)
        except (AttributeError, OSError):
            self.sentinel = None

    @classmethod
    def start(cls, python: str):
        import socket
        import subprocess
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        code = "import sys; from vla_bench.service import _external_main; _external_main(int(sys.argv[1]))"
        try:
            popen = subprocess.Popen([python, "-c", code, str(theirs.fileno())], pass_fds=(theirs.fileno(),),
                                     stdin=subprocess.DEVNULL)
        except OSError as exc:
            ours.close()
            raise VlaBenchError(f"could not start the policy service with --policy-python {python}: {exc}") from None
        finally:
            theirs.close()
        return cls(popen), Connection(ours.detach())

    @property
    def exitcode(self) -> int | None:
        return self.popen.poll()

    def is_alive(self) -> bool:
        return self.popen.poll() is None

    def join(self, timeout: float | None = None) -> None:
        import subprocess

        try:
            self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
        if self.popen.returncode is not None and self.sentinel is not None:
            os.close(self.sentinel)
            self.sentinel = None

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.join(5)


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
    retire: bool = False


class LocalBackend:
    """N worker processes on this machine (spawned, so simulators never inherit a forked state)."""

    def __init__(self, workers: int = 1, max_worker_restarts: int = 20):
        if workers < 1:
            raise VlaBenchError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.max_worker_restarts = max_worker_restarts

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
            on_ready: OnReady | None = None, attempts: dict[str, int] | None = None) -> None:
        from multiprocessing.connection import wait

        pool = _Pool(self, job, episodes, on_result, attempts or {})
        try:
            pool.services.start_all(on_ready)
            if pool.job.service_addresses:
                on_ready = None  # the served policy was recorded; workers report the same one
            pool.slots = [pool.spawn() for _ in range(min(self.workers, len(pool.queue)))]
            while pool.queue or any(s.current for s in pool.slots):
                pool.services.check(None, self.max_worker_restarts)
                pool.dispatch()
                ready = wait(pool.waitables(), timeout=1.0)
                for s in list(pool.slots):
                    pool.tend(s, ready, on_ready)
        finally:
            pool.close()


class _Pool:
    """One ``LocalBackend.run``: the queue of (episode, attempt), the worker slots, the policy services."""

    def __init__(self, backend: LocalBackend, job: Job, episodes: list[EpisodeSpec], on_result: OnResult,
                 attempts: dict[str, int]):
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")
        self.backend, self.on_result = backend, on_result
        self.sockets = tempfile.TemporaryDirectory(prefix="vla-bench-") if job.policy_workers else None
        if self.sockets is not None:  # the services listen on Unix sockets only this user can reach
            job = replace(job, service_addresses=tuple(os.path.join(self.sockets.name, f"policy{i}.sock")
                                                        for i in range(job.policy_workers)),
                          service_authkey=os.urandom(16))
        self.job = job
        self.queue = deque((s, attempts.get(s.episode_id, 1)) for s in episodes)
        self.slots: list[_Slot] = []
        self.restarts = 0
        self.spawned = 0
        self.services = _Services(self.ctx, job)

    def spawn(self) -> _Slot:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(self.job, child, self.spawned), daemon=True)
        self.spawned += 1
        proc.start()
        child.close()
        return _Slot(proc, parent)

    def finish(self, slot: _Slot, result: EpisodeResult) -> None:
        spec, attempt = slot.current
        slot.current = None
        self.on_result(result)
        if retryable(result, self.job.max_attempts):
            self.queue.appendleft((spec, attempt + 1))
            slot.retire = result.error_kind != ErrorKind.SERVICE  # a retry runs on a fresh worker

    def dispatch(self) -> None:
        for s in self.slots:
            if s.ready and s.current is None and self.queue:
                s.current = self.queue.popleft()
                s.started = time.monotonic()
                s.conn.send((s.current[0].to_dict(), s.current[1]))

    def waitables(self) -> list:
        return [s.conn for s in self.slots] + [s.proc.sentinel for s in self.slots] + self.services.sentinels()

    def tend(self, s: _Slot, ready: list, on_ready: OnReady | None) -> None:
        """Read what worker ``s`` sent; retire it after an error, replace it when it died or timed out."""
        dead = False
        if s.conn in ready or s.proc.sentinel in ready:
            dead = self._drain(s, on_ready) or not s.proc.is_alive()
        if s.retire and s.current is None and not dead:
            try:
                s.conn.send(None)  # the errored worker goes; a fresh one takes its place
            except (OSError, BrokenPipeError):
                pass
            s.proc.join(10)
            self.slots.remove(s)
            s.conn.close()
            if self.queue:
                self.slots.append(self.spawn())
            return
        timed_out = bool(self.job.episode_timeout and s.current is not None
                         and time.monotonic() - s.started > self.job.episode_timeout)
        if timed_out:
            s.proc.kill()
            s.proc.join(5)
            dead = True
        if dead:
            self._replace_dead(s, timed_out)

    def _drain(self, s: _Slot, on_ready: OnReady | None) -> bool:
        """Handle every message waiting on ``s``'s pipe; True when the pipe is broken (the worker is gone)."""
        try:
            while s.conn.poll():
                kind, payload = s.conn.recv()
                if kind == "init_error":
                    raise VlaBenchError(f"could not start a worker: {payload}")
                if kind == "ready":
                    s.ready = True
                    if on_ready:
                        on_ready(payload)
                elif kind == "result":
                    self.finish(s, EpisodeResult.from_dict(payload))
        except (EOFError, OSError):
            return True
        return False

    def _replace_dead(self, s: _Slot, timed_out: bool) -> None:
        """A worker died (or was killed at its time-out): its episode fails as a crash, a fresh worker starts."""
        job = self.job
        s.proc.join(5)
        reason = f"episode timed out after {job.episode_timeout:g} s" if timed_out else _exit_reason(s.proc.exitcode)
        if s.current is not None:
            spec, attempt = s.current
            self.finish(s, EpisodeResult(episode_id=spec.episode_id, index=spec.index, task=spec.task,
                                         success=False, attempt=attempt,
                                         error=f"WorkerCrash: {reason} while running this episode",
                                         metrics={"error_kind": str(ErrorKind.CRASH)},
                                         wall_time=time.monotonic() - s.started))
        elif not s.ready:
            raise VlaBenchError(f"a worker died while starting up ({reason})")
        self.slots.remove(s)
        s.conn.close()
        if self.queue and len(self.slots) < self.backend.workers:
            self.restarts += 1
            if self.restarts > self.backend.max_worker_restarts:
                raise VlaBenchError(f"workers died {self.restarts} times; giving up (last: {reason})")
            self.slots.append(self.spawn())

    def close(self) -> None:
        for s in self.slots:
            try:
                s.conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        for s in self.slots:
            s.proc.join(10)
            if s.proc.is_alive():
                s.proc.kill()
                s.proc.join(2)
        self.services.stop()
        if self.sockets is not None:
            self.sockets.cleanup()


def make_backend(name: str, workers: int, ray_address: str | None = None) -> Backend:
    if name == "local":
        return InProcessBackend() if workers == 0 else LocalBackend(workers)
    if name == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise VlaBenchError(f"the ray backend needs ray: pip install 'vla-bench[ray]' ({exc})") from None
        from vla_bench.ray_backend import RayBackend

        return RayBackend(max(1, workers), address=ray_address)
    raise VlaBenchError(f"unknown backend {name!r}; choose 'local' or 'ray'")
