"""The policy service: one process owns the model and answers every env worker, batching their requests.

Env workers talk to it through ``ServedPolicy`` (a ``SessionPolicy`` whose sessions live in the service).
Requests from all workers are collected and run as ONE ``act_batch`` call when ``max_batch`` requests are
waiting, when every open session is waiting (nobody else can add to the batch), or ``max_wait_ms`` after
the oldest one arrived, whichever comes first. Each request carries a number; a reply is matched to it, so
a late reply can never be taken for the answer to a later step.

A policy exception fails only the sessions whose requests raised (the batch is rerun one by one to find
them); the service goes on. If the service process dies, its workers' in-flight episodes fail with
``PolicyServiceError`` (retried like a crashed worker) and the backend starts a new service.
"""
from __future__ import annotations

import os
import signal
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Client, Connection, Listener, wait
from typing import Any

import numpy as np

from vla_bench import registry
from vla_bench.episode import die_with_parent
from vla_bench.policy import Session, SessionPolicy, as_policy, describe
from vla_bench.types import EpisodeSpec, ErrorKind, Observation, VlaBenchError


class PolicyServiceError(VlaBenchError):
    """The policy service could not answer (it crashed or went away); the episode is retried."""

    error_kind = ErrorKind.SERVICE


@dataclass(frozen=True)
class ServiceConfig:
    """Where a policy service listens and how it batches. ``device`` is passed to the policy as its
    ``device`` option when given."""

    address: str
    authkey: bytes
    max_batch: int = 8
    max_wait_ms: float = 5.0

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise VlaBenchError(f"--max-batch must be >= 1, got {self.max_batch}")
        if self.max_wait_ms < 0:
            raise VlaBenchError(f"--max-wait-ms must be >= 0, got {self.max_wait_ms}")


class Batcher:
    """The batching core, independent of transport: ``submit`` requests, ``due`` says when to run."""

    def __init__(self, policy: SessionPolicy, max_batch: int, max_wait_ms: float):
        self.policy, self.max_batch, self.max_wait = policy, max_batch, max_wait_ms / 1000.0
        self.sessions: dict[str, Session] = {}
        self.pending: list[tuple[Any, int, str, Observation, float]] = []  # (reply_to, req, sid, obs, t)
        self.batches: list[int] = []  # sizes, for stats

    def reset(self, sid: str, episode: EpisodeSpec, action_spec) -> None:
        session = self.sessions.get(sid)
        if session is None or session.episode.episode_id != episode.episode_id:
            session = self.sessions[sid] = Session(sid, episode, action_spec)
        self.policy.reset(session)

    def end(self, sid: str) -> None:
        session = self.sessions.pop(sid, None)
        if session is not None:
            self.policy.end(session)

    def submit(self, reply_to: Any, req: int, sid: str, obs: Observation) -> None:
        self.pending.append((reply_to, req, sid, obs, time.monotonic()))

    def due(self, now: float) -> float | None:
        """0 when a batch should run now, else seconds until it should (None: nothing pending)."""
        if not self.pending:
            return None
        waiting = {p[2] for p in self.pending}
        if len(self.pending) >= self.max_batch or waiting >= set(self.sessions):
            return 0.0
        return max(0.0, self.pending[0][4] + self.max_wait - now)

    def run(self) -> list[tuple[Any, int, str, Any]]:
        """Run one batch; returns (reply_to, req, kind, payload) with kind 'action' or 'error'."""
        return self.compute(self.take())

    def take(self) -> list:
        """The next batch, removed from the queue (call from the thread that submits)."""
        batch, self.pending = self.pending[: self.max_batch], self.pending[self.max_batch:]
        return batch

    def compute(self, batch: list) -> list[tuple[Any, int, str, Any]]:
        """One ``act_batch`` over ``batch`` (may run on another thread than ``submit``)."""
        known = [p for p in batch if p[2] in self.sessions]
        out = [(p[0], p[1], "error", ("episode", f"no session {p[2]!r} (reset it first)"))
               for p in batch if p[2] not in self.sessions]
        if not known:
            return out
        self.batches.append(len(known))
        sessions = [self.sessions[p[2]] for p in known]
        try:
            actions = self.policy.act_batch(sessions, [p[3] for p in known])
            if len(actions) != len(known):
                raise VlaBenchError(f"act_batch returned {len(actions)} actions for {len(known)} sessions")
            return out + [(p[0], p[1], "action", np.asarray(a)) for p, a in zip(known, actions)]
        except Exception:
            if len(known) == 1:
                p = known[0]
                return out + [(p[0], p[1], "error", ("episode", _error_text()))]
        for p, s in zip(known, sessions):  # find the sessions that fail on their own
            try:
                out.append((p[0], p[1], "action", np.asarray(self.policy.act_batch([s], [p[3]])[0])))
            except Exception:
                out.append((p[0], p[1], "error", ("episode", _error_text())))
        return out


async def drain(batcher: Batcher, compute) -> None:
    """The asyncio side of a ``Batcher`` (the Ray policy actor, ``vla-bench serve``): run batches while
    requests wait; ``compute(batch)`` is awaited and its replies resolve the requests' futures."""
    import asyncio

    while batcher.pending:
        due = batcher.due(time.monotonic())
        if due:
            await asyncio.sleep(due)
            continue
        for fut, _, kind, payload in await compute(batcher.take()):
            if not fut.done():
                fut.set_result((kind, payload))
        await asyncio.sleep(0)  # let requests that arrived meanwhile join the next batch


def _error_text() -> str:
    import sys

    exc = sys.exc_info()[1]
    tb = traceback.extract_tb(exc.__traceback__) if exc else []
    loc = f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{loc}"


def check_interpreter(path: str) -> dict[str, str]:
    """``--policy-python``: that interpreter must exist and import vla_bench's core (not the simulators).
    Returns {"path", "python"} (its version); a one-line VlaBenchError says what to do otherwise."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    fix = f"install vla-bench there: {path} -m pip install -e {repo} --no-deps, then the core dependencies"
    if not os.path.isfile(path) or not os.access(path, os.X_OK):
        raise VlaBenchError(f"--policy-python {path}: no executable file there (give a Python 3.11 interpreter, "
                            "e.g. .venv-other/bin/python)")
    code = "import sys, vla_bench.service; print(sys.version.split()[0])"
    try:
        out = subprocess.run([path, "-c", code], capture_output=True, text=True, timeout=120,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError) as exc:
        raise VlaBenchError(f"--policy-python {path}: cannot run it ({exc}); {fix}") from None
    if out.returncode != 0:
        why = (out.stderr.strip().splitlines() or [f"exit code {out.returncode}"])[-1]
        raise VlaBenchError(f"--policy-python {path} cannot import vla_bench ({why}); {fix}")
    return {"path": path, "python": out.stdout.strip()}


def _external_main(fd: int) -> None:
    """The entry of a service started under another interpreter (``--policy-python``): the parent sends
    (policy, options, ServiceConfig) on the inherited socket ``fd``, which then serves as ``ready``."""
    import sys
    from multiprocessing.connection import Connection as _Conn

    conn = _Conn(fd)
    policy, options, config = conn.recv()
    serve_forever(policy, options, config, conn,
                  interpreter={"path": sys.executable, "python": sys.version.split()[0]})


def serve_forever(policy_name: str, policy_options: dict[str, Any], config: ServiceConfig, ready=None,
                  interpreter: dict[str, str] | None = None) -> None:
    """Build the policy, listen on ``config.address`` and answer until the parent sends None on ``ready``
    or goes away. ``ready`` (a Connection) gets ("ready", describe(policy)) or ("init_error", message).
    ``interpreter`` (the Python it runs under, when not the driver's) is added to the description."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    try:
        policy = as_policy(registry.make_policy(policy_name, **policy_options), policy_name)
        listener = Listener(config.address, family="AF_UNIX", authkey=config.authkey)
    except BaseException as exc:
        msg = str(exc) if isinstance(exc, VlaBenchError) else registry.raised_where(exc)  # one line
        if ready is not None:
            ready.send(("init_error", msg))
        return
    info = describe(policy, policy_name)
    if interpreter:
        info = {**info, "interpreter": interpreter}
    batcher = Batcher(policy, config.max_batch, config.max_wait_ms)
    conns: list[Connection] = []
    owner: dict[str, Connection] = {}
    import threading

    accepted: list[Connection] = []
    lock = threading.Lock()

    def accept_loop() -> None:
        while True:
            try:
                c = listener.accept()
            except OSError:
                return
            with lock:
                accepted.append(c)

    threading.Thread(target=accept_loop, daemon=True).start()
    if ready is not None:
        ready.send(("ready", info))
    try:
        while True:
            with lock:
                if accepted:
                    for c in accepted:
                        c.send(("hello", info))
                    conns += accepted
                    accepted.clear()
            now = time.monotonic()
            due = batcher.due(now)
            timeout = 0.05 if due is None else min(due, 0.05)
            watch = conns + ([ready] if ready is not None else [])
            for c in (wait(watch, timeout=timeout) if watch else (time.sleep(timeout) or [])):
                if c is ready:
                    try:
                        if ready.recv() is None:
                            return
                    except EOFError:
                        return
                    continue
                try:
                    while c.poll():
                        _handle(c.recv(), c, batcher, owner)
                except (EOFError, OSError):
                    conns.remove(c)
                    for sid in [s for s, o in owner.items() if o is c]:
                        owner.pop(sid)
                        batcher.end(sid)
                    batcher.pending = [p for p in batcher.pending if p[0] is not c]
            while batcher.due(time.monotonic()) == 0.0:
                for reply_to, req, kind, payload in batcher.run():
                    try:
                        reply_to.send((kind, req, payload))
                    except (OSError, BrokenPipeError):
                        pass
    finally:
        listener.close()
        policy.close()


def _handle(msg, conn: Connection, batcher: Batcher, owner: dict[str, Connection]) -> None:
    op, req = msg[0], msg[1]
    try:
        if op == "act":
            sid, obs = msg[2], msg[3]
            batcher.submit(conn, req, sid, obs)
            return
        if op == "reset":
            sid, episode, action_spec = msg[2], EpisodeSpec.from_dict(msg[3]), msg[4]
            owner[sid] = conn
            batcher.reset(sid, episode, action_spec)
        elif op == "end":
            owner.pop(msg[2], None)
            batcher.end(msg[2])
        else:
            raise VlaBenchError(f"unknown request {op!r}")
        conn.send(("ok", req, None))
    except Exception:
        conn.send(("error", req, ("episode", _error_text())))


class ServedPolicy(SessionPolicy):
    """The env worker's side: sessions live in the service; every call is a numbered request."""

    def __init__(self, address: str, authkey: bytes, timeout: float | None = None):
        self._options = {}
        self.address, self.authkey, self.timeout = address, authkey, timeout
        self._conn: Connection | None = None
        self._req = 0
        self.info = self._connect()
        self.name = self.info["name"]
        self.cameras = None if self.info["cameras"] is None else tuple(self.info["cameras"])
        self.image_size, self.privileged = self.info["image_size"], self.info["privileged"]

    def _connect(self) -> dict[str, Any]:
        deadline = time.monotonic() + 60
        while True:
            try:
                self._conn = Client(self.address, family="AF_UNIX", authkey=self.authkey)
                kind, info = self._conn.recv()
                return info
            except (OSError, EOFError) as exc:
                if time.monotonic() > deadline:
                    raise PolicyServiceError(f"policy service at {self.address} is not answering: {exc}")
                time.sleep(0.1)

    def _call(self, *msg) -> Any:
        if self._conn is None:
            self._connect()
        self._req += 1
        req = self._req
        try:
            self._conn.send((msg[0], req, *msg[1:]))
            while True:
                if self.timeout is not None and not self._conn.poll(self.timeout):
                    raise PolicyServiceError(f"policy service did not answer within {self.timeout:g} s")
                kind, got, payload = self._conn.recv()
                if got == req:
                    break  # an older request's late reply is dropped, never applied to this step
        except (EOFError, OSError, BrokenPipeError) as exc:
            self._conn = None
            raise PolicyServiceError(f"policy service went away ({type(exc).__name__}); the episode is retried")
        if kind == "error":
            _, text = payload
            raise RuntimeError(f"in the policy service: {text}")
        return payload

    def reset(self, session: Session) -> None:
        self._call("reset", session.id, session.episode.to_dict(), session.action_spec)

    def act(self, session: Session, obs: Observation) -> np.ndarray:
        if obs.privileged is not None and not self.privileged:
            obs.privileged = None
        return self._call("act", session.id, obs)

    def end(self, session: Session) -> None:
        try:
            self._call("end", session.id)
        except (PolicyServiceError, RuntimeError):
            pass

    def config(self) -> dict[str, Any]:
        return dict(self.info["options"])

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
