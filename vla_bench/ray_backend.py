"""The Ray backend: env workers are Ray actors (CPU), the policy service is a Ray actor (``num_gpus`` when
the policy runs on CUDA; ``--policy-workers N`` replicas), results flow back to the driver, which stays the
only writer of the run (resume, lock and manifest exactly as with the local backend).

An actor lost with its node (or killed) loses only its in-flight episode: it is recorded as an
infrastructure error (``error_kind`` "node_lost", never counted as a policy failure in a later retry) and
retried on another actor. ``--ray-address auto`` joins a running cluster; without it a local Ray instance
is started for the run.
"""
from __future__ import annotations

import asyncio
import time
from collections import deque
from typing import Any

import numpy as np
import ray
from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError, RayTaskError

from vla_bench.episode import Job, Worker, quiet_fds, quiet_stdout, retryable
from vla_bench.policy import Session, SessionPolicy, as_policy
from vla_bench.types import EpisodeResult, EpisodeSpec, ErrorKind, Observation, VlaBenchError

LOST = (RayActorError, ActorDiedError, ActorUnavailableError)


@ray.remote
class PolicyActor:
    """The policy service as an async actor: requests from all env actors are batched (``service.Batcher``)."""

    def __init__(self, policy: str, options: dict[str, Any], max_batch: int, max_wait_ms: float):
        from vla_bench import registry
        from vla_bench.policy import describe
        from vla_bench.service import Batcher

        self.policy = as_policy(registry.make_policy(policy, **options), policy)
        self.info = describe(self.policy, policy)
        self.batcher = Batcher(self.policy, max_batch, max_wait_ms)
        self._loop_task = None

    async def ready(self) -> dict[str, Any]:
        return self.info

    async def reset(self, sid: str, episode: dict, action_spec) -> None:
        self.batcher.reset(sid, EpisodeSpec.from_dict(episode), action_spec)

    async def end(self, sid: str) -> None:
        self.batcher.end(sid)

    async def act(self, sid: str, obs: Observation):
        fut = asyncio.get_running_loop().create_future()
        self.batcher.submit(fut, 0, sid, obs)
        if self._loop_task is None or self._loop_task.done():
            self._loop_task = asyncio.ensure_future(self._drain())
        kind, payload = await fut
        if kind == "error":
            raise RuntimeError(f"in the policy service: {payload[1]}")
        return payload

    async def _drain(self) -> None:
        from vla_bench.service import drain

        async def compute(batch):
            return self.batcher.compute(batch)

        await drain(self.batcher, compute)


class RayServedPolicy(SessionPolicy):
    """An env actor's view of a ``PolicyActor``."""

    def __init__(self, handle, info: dict[str, Any]):
        self._options = {}
        self.handle, self.info = handle, info
        self.name, self.privileged = info["name"], info["privileged"]
        self.cameras = None if info["cameras"] is None else tuple(info["cameras"])
        self.image_size = info["image_size"]

    def _get(self, ref):
        from vla_bench.service import PolicyServiceError

        try:
            return ray.get(ref)
        except LOST as exc:
            raise PolicyServiceError(f"the policy actor went away ({type(exc).__name__})") from None
        except RayTaskError as exc:
            raise RuntimeError(str(exc.cause) if exc.cause else str(exc)) from None

    def reset(self, session: Session) -> None:
        self._get(self.handle.reset.remote(session.id, session.episode.to_dict(), session.action_spec))

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        return self._get(self.handle.act.remote(session.id, obs))

    def end(self, session: Session) -> None:
        try:
            self._get(self.handle.end.remote(session.id))
        except Exception:
            pass

    def config(self) -> dict[str, Any]:
        return dict(self.info["options"])


@ray.remote(num_cpus=1, max_restarts=0)
class EnvActor:
    """One env worker: the suite's env and the policy (its own, or a handle to a policy actor)."""

    def __init__(self, job: Job, index: int, service=None, service_info=None):
        quiet_stdout()
        policy = RayServedPolicy(service, service_info) if service is not None else None
        with quiet_fds():
            self.worker = Worker(job, index, policy=policy)

    def ready(self) -> dict[str, Any]:
        return self.worker.policy_config()

    def run(self, spec: dict, attempt: int) -> dict:
        return self.worker.run(EpisodeSpec.from_dict(spec), attempt).to_dict()


class RayBackend:
    """``workers`` env actors (and ``Job.policy_workers`` policy actors) on a Ray cluster."""

    def __init__(self, workers: int = 1, address: str | None = None, max_actor_restarts: int = 20,
                 init_options: dict[str, Any] | None = None):
        self.workers, self.address = workers, address
        self.max_actor_restarts = max_actor_restarts
        self.init_options = dict(init_options or {})

    def _init(self) -> bool:
        if self.address and self.address != "auto":
            _check_reachable(self.address)  # ray.init would retry an unreachable address for minutes
        if ray.is_initialized():
            return False
        opts = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False,
                **self.init_options}
        try:
            ray.init(address=self.address, **opts)
        except ConnectionError as exc:
            raise VlaBenchError(f"could not join the Ray cluster at {self.address!r}: {exc}") from None
        return True

    def run(self, job: Job, episodes: list[EpisodeSpec], on_result, on_ready=None,
            attempts: dict[str, int] | None = None) -> None:
        started_ray = self._init()
        attempts = attempts or {}
        queue = deque((s, attempts.get(s.episode_id, 1)) for s in episodes)
        services, infos = [], []
        pending: dict[Any, tuple[Any, EpisodeSpec, int, float]] = {}
        starting: dict[Any, tuple[Any, float]] = {}  # ready() ref -> (actor, since)
        idle: list[Any] = []
        made = 0
        try:
            gpus = 1 if str(job.policy_options.get("device", "")).startswith("cuda") else 0
            for _ in range(job.policy_workers):
                svc = PolicyActor.options(num_gpus=gpus, num_cpus=0 if gpus else 1).remote(
                    job.policy, job.policy_options, job.max_batch, job.max_wait_ms)
                infos.append(self._ready(svc))
                services.append(svc)
            if infos and on_ready:
                on_ready(infos[0])

            def start_actor() -> None:
                nonlocal made
                i, made = made, made + 1
                svc = services[i % len(services)] if services else None
                actor = EnvActor.remote(job, i, svc, infos[i % len(infos)] if infos else None)
                starting[actor.ready.remote()] = (actor, time.monotonic())

            for _ in range(min(self.workers, len(queue))):
                start_actor()
            first = True
            while queue or pending:
                while idle and queue:
                    actor = idle.pop()
                    spec, attempt = queue.popleft()
                    pending[actor.run.remote(spec.to_dict(), attempt)] = (actor, spec, attempt, time.monotonic())
                done, _ = ray.wait(list(pending) + list(starting), num_returns=1, timeout=1.0)
                for ref in done:
                    if ref in starting:
                        actor, _since = starting.pop(ref)
                        try:
                            config = self._ready_ref(ref)
                        except VlaBenchError:
                            if first:
                                raise  # the first worker cannot start: the run cannot work
                            continue  # lost while starting (e.g. its node went away): others go on
                        if on_ready and not services and first:
                            on_ready(config)
                        first = False
                        idle.append(actor)
                        continue
                    actor, spec, attempt, t0 = pending.pop(ref)
                    try:
                        result = EpisodeResult.from_dict(ray.get(ref))
                        keep = result.error is None or result.error_kind in (ErrorKind.ACTION, ErrorKind.SERVICE)
                    except LOST as exc:
                        result = _lost(spec, attempt, t0, f"the env actor was lost ({type(exc).__name__}: "
                                                          f"{str(exc).splitlines()[0][:200]})")
                        keep = False
                    on_result(result)
                    if retryable(result, job.max_attempts):
                        queue.appendleft((spec, attempt + 1))
                    if keep:
                        idle.append(actor)
                        continue
                    if result.error_kind != ErrorKind.NODE_LOST:
                        ray.kill(actor, no_restart=True)  # a retry runs on a fresh actor
                    if made - self.workers >= self.max_actor_restarts:
                        raise VlaBenchError(f"env actors were replaced {made - self.workers} times; giving up")
                    if queue and len(idle) + len(pending) + len(starting) < self.workers:
                        start_actor()  # scheduled when the cluster has room; the others go on meanwhile
                if job.episode_timeout:
                    self._timeouts(job, pending, queue, on_result, start_actor)
                if queue and not (idle or pending) and starting:
                    waited = time.monotonic() - min(t for _, t in starting.values())
                    if waited > 600:
                        raise VlaBenchError("no Ray env worker could be scheduled for 600 s (not enough CPUs "
                                            "left in the cluster?)")
        finally:
            for actor, *_rest in list(pending.values()) + list(starting.values()):
                ray.kill(actor, no_restart=True)
            if started_ray:
                ray.shutdown()

    def _timeouts(self, job, pending, queue, on_result, start_actor) -> None:
        for ref, (actor, spec, attempt, t0) in list(pending.items()):
            if time.monotonic() - t0 > job.episode_timeout:
                pending.pop(ref)
                ray.kill(actor, no_restart=True)
                result = EpisodeResult(spec.episode_id, spec.index, spec.task, False, attempt=attempt,
                                       error=f"WorkerCrash: episode timed out after {job.episode_timeout:g} s "
                                             "while running this episode", metrics={"error_kind": str(ErrorKind.CRASH)})
                on_result(result)
                if retryable(result, job.max_attempts):
                    queue.appendleft((spec, attempt + 1))
                start_actor()

    def _ready(self, actor) -> dict[str, Any]:
        return self._ready_ref(actor.ready.remote())

    def _ready_ref(self, ref) -> dict[str, Any]:
        try:
            return ray.get(ref)
        except RayTaskError as exc:
            cause = exc.cause
            msg = str(cause) if isinstance(cause, VlaBenchError) else str(exc)
            raise VlaBenchError(f"could not start a Ray worker:\n{msg}") from None
        except LOST as exc:
            raise VlaBenchError(f"a Ray worker died while starting up: {str(exc).splitlines()[0]}") from None


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise VlaBenchError(f"--ray-address must be auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise VlaBenchError(f"no Ray cluster answers at {address} ({exc}); start one there with "
                            f"`ray start --head --port {port}` or pass --ray-address auto") from None


def _lost(spec: EpisodeSpec, attempt: int, t0: float, reason: str) -> EpisodeResult:
    return EpisodeResult(spec.episode_id, spec.index, spec.task, False, attempt=attempt,
                         error=f"NodeLost: {reason} while running this episode",
                         metrics={"error_kind": str(ErrorKind.NODE_LOST)}, wall_time=time.monotonic() - t0)
