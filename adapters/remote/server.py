"""Serve any vla-bench Policy over openpi's WebSocket protocol (see protocol.py for the frames).

``serve(policy, host="127.0.0.1", port=8000)`` blocks; ``PolicyServer(...).start()`` runs it in a background
thread (tests, benchmarks). CLI: ``vla-bench serve --policy NAME [--policy-arg k=v ...]``.

One policy object serves every client, each connection through its own ``Session`` (so a stateful policy
keeps every client's history apart, and no client's call resets another's episode). Observations from all
connections are batched (``--max-batch``, ``--max-wait-ms``) into one ``act_batch`` call on a worker thread,
so the event loop keeps answering ``/healthz``, pings and other clients while a model computes. A client that
times out drops its connection, so a late reply is never read as the answer to a later request.

Limits: frames over ``max_frame_mb`` (default 16 MB: four 640x480 camera images and change) are refused
and the connection closed (1009); at most ``max_queue`` frames (default 1) are buffered per connection beyond
the one being answered (then the server stops reading that socket: TCP back-pressure), and at most
``max_connections`` (default 32) connections are open at once (more get HTTP 503). So the server's memory
stays under idle + ``max_connections x (max_queue + 3) x max_frame_mb`` (decoded, queued, being parsed, and
the allocator's slack); README.md of this package has the measurement. With an API key, an address that sends ``max_key_failures``
wrong keys (default 5) within a minute is locked out for ``lockout_s`` seconds (HTTP 429, key not even
compared), each wrong key is answered after a growing delay, and refusals are logged at most once per 10 s
per address (with a count). Any error (bad
frame, wrong-shaped observation, policy exception, invalid action) is sent to that client as a one-line
text frame and its connection is closed with code 1011; the traceback goes to the server log only. Log
lines carry a timestamp and the client address, refused keys included. ``/healthz`` answers 503 when a
policy call has been running longer than ``hung_after`` seconds, with the age of the last successful call.
"""
from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import hmac
import http
import ipaddress
import itertools
import logging
import os
import threading
import time
import traceback
from typing import Any

from vla_bench.policy import Session, as_policy
from vla_bench.service import Batcher, drain
from vla_bench.types import ActionSpec, EpisodeSpec, VlaBenchError

from . import protocol as P

log = logging.getLogger("vla_bench.remote.server")


class _Connection:
    ids = itertools.count(1)

    def __init__(self, default_spec: ActionSpec, address: Any = None):
        self.id = next(self.ids)
        self.address = address
        self.episode: EpisodeSpec | None = None
        self.action_spec = default_spec
        self.episodes = 0
        self.session: Session | None = None
        self.prev_total_ms: float | None = None

    @property
    def sid(self) -> str:
        return f"c{self.id}"


class _KeyGuard:
    """Wrong API keys per client address: a growing delay, a lock-out after ``limit`` within ``window`` s, and
    log lines at most once per ``log_every`` s per address (the rest counted into the next line)."""

    def __init__(self, limit: int = 5, lockout_s: float = 60.0, window: float = 60.0, log_every: float = 10.0):
        self.limit, self.lockout_s, self.window, self.log_every = limit, lockout_s, window, log_every
        self.fails: dict[str, list[float]] = {}
        self.locked: dict[str, float] = {}
        self.unlogged: dict[str, int] = {}
        self.logged_at: dict[str, float] = {}

    def locked_for(self, addr: str, now: float) -> float:
        until = self.locked.get(addr, 0.0)
        if until <= now:
            self.locked.pop(addr, None)
            return 0.0
        return until - now

    def failed(self, addr: str, now: float) -> float:
        """Record a wrong key; returns the delay before answering it."""
        recent = [t for t in self.fails.get(addr, []) if now - t < self.window] + [now]
        self.fails[addr] = recent
        if len(recent) >= self.limit:
            self.locked[addr] = now + self.lockout_s
            self.fails.pop(addr, None)
            self.log(addr, now, f"{len(recent)} wrong API keys within {self.window:.0f} s: locked out for "
                                f"{self.lockout_s:.0f} s (HTTP 429)", force=True)
        else:
            self.log(addr, now, "missing or wrong API key (401)")
        return min(0.05 * 2 ** (len(recent) - 1), 2.0)

    def log(self, addr: str, now: float, what: str, force: bool = False) -> None:
        if not force and now - self.logged_at.get(addr, -1e9) < self.log_every:
            self.unlogged[addr] = self.unlogged.get(addr, 0) + 1
            return
        more = self.unlogged.pop(addr, 0)
        log.warning("refused %s: %s%s", addr, what, f" ({more} more refusals not logged)" if more else "")
        self.logged_at[addr] = now
        if len(self.logged_at) > 10000:  # many addresses: forget the oldest
            for a in sorted(self.logged_at, key=self.logged_at.get)[:5000]:
                self.logged_at.pop(a, None)
                self.fails.pop(a, None)


class PolicyServer:
    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
                 metadata: dict[str, Any] | None = None, action_spec: ActionSpec | None = None,
                 obs_map: dict[str, str] | None = None, announce: bool = False, max_batch: int = 8,
                 max_wait_ms: float = 2.0, max_frame_mb: float = 16.0, max_queue: int = 1,
                 hung_after: float = 300.0, max_connections: int = 32, max_key_failures: int = 5,
                 lockout_s: float = 60.0):
        self.announce = announce
        policy = as_policy(policy, getattr(policy, "name", type(policy).__name__))
        self.policy, self.host, self.port, self.api_key = policy, host, port, api_key or None
        if max_frame_mb <= 0:
            raise VlaBenchError(f"--max-frame-mb must be positive, got {max_frame_mb}")
        if max_connections < 1 or max_queue < 1:
            raise VlaBenchError(f"--max-connections and --max-queue must be >= 1, got {max_connections} and "
                                f"{max_queue}")
        if max_key_failures < 1 or lockout_s < 0:
            raise VlaBenchError(f"--max-key-failures must be >= 1 and --lockout-s >= 0, got {max_key_failures} "
                                f"and {lockout_s}")
        self.max_size, self.max_queue, self.hung_after = int(max_frame_mb * (1 << 20)), max_queue, hung_after
        self.max_connections, self._open = max_connections, 0
        self.keys = _KeyGuard(max_key_failures, lockout_s)
        self.batcher = Batcher(policy, max_batch, max_wait_ms)
        self._drain_task: asyncio.Task | None = None
        self._busy_since: float | None = None
        self._last_ok: float | None = None
        self.action_spec = action_spec or P.LIBERO_ACTION_SPEC
        self.obs_map = dict(P.OPENPI_LIBERO_TO_OBS, **(obs_map or {}))
        for target in self.obs_map.values():
            P.check_target(target)
        config = getattr(policy, "config", None)
        self.metadata = P.plain(dict(metadata or {}))
        self.metadata["vla_bench"] = P.plain({
            "protocol": P.PROTOCOL_VERSION, "episode_control": True,
            "policy": getattr(policy, "name", type(policy).__name__),
            "policy_config": config() if callable(config) else {},
            "privileged": bool(getattr(policy, "privileged", False)),
            "cameras": getattr(policy, "cameras", None),
            "image_size": getattr(policy, "image_size", None),
            "default_action_spec": P.action_spec_to_dict(self.action_spec),
        })
        self._metadata_frame = P.packb(self.metadata)
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    def serve_forever(self) -> None:
        asyncio.run(self._main())

    def start(self, timeout: float = 10.0) -> "PolicyServer":
        """Serve from a daemon thread; returns once the port is bound (``self.port`` is the real one)."""
        self._thread = threading.Thread(target=self.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise VlaBenchError(f"policy server did not start on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)
        self._executor.shutdown(wait=False)

    @property
    def url(self) -> str:
        return f"ws://{_host_in_url(self.host)}:{self.port}"

    async def _main(self) -> None:
        import websockets.asyncio.server as ws_server

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        try:
            server = await ws_server.serve(self._handler, self.host, self.port, compression=None,
                                           max_size=self.max_size, max_queue=(self.max_queue, 0),
                                           process_request=self._process_request)
        except OSError as exc:
            self._error = exc
            self._ready.set()
            raise VlaBenchError(f"cannot listen on {self.host}:{self.port}: {exc}") from exc
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        if self.announce:
            print(f"serving {getattr(self.policy, 'name', 'policy')} on {self.url}", flush=True)
        try:
            await self._stop.wait()
        finally:
            server.close()
            await server.wait_closed()

    # ------------------------------------------------------------------ HTTP side
    async def _process_request(self, connection, request):
        if request.path == "/healthz":
            now = time.monotonic()
            last = "never" if self._last_ok is None else f"{now - self._last_ok:.1f} s ago"
            if self._busy_since is not None and now - self._busy_since > self.hung_after:
                return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                          f"HUNG: a policy call has run for {now - self._busy_since:.0f} s; "
                                          f"last successful call {last}\n")
            return connection.respond(http.HTTPStatus.OK, f"OK; last successful call {last}\n")
        if self.api_key is not None:
            addr = _address(connection.remote_address)
            now = time.monotonic()
            wait = self.keys.locked_for(addr, now)
            if wait:
                self.keys.log(addr, now, f"locked out for {wait:.0f} s more after repeated wrong API keys (429)")
                return connection.respond(http.HTTPStatus.TOO_MANY_REQUESTS,
                                          f"too many wrong API keys from {addr}; retry in {wait:.0f} s\n")
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.api_key}".encode()):
                await asyncio.sleep(self.keys.failed(addr, now))  # back-off: a guess costs more and more
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if self._open >= self.max_connections:
            log.warning("refused %s: %d connections open (--max-connections) (503)", connection.remote_address,
                        self._open)
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"server busy: {self._open} connections open, the most it takes "
                                      f"(--max-connections {self.max_connections})\n")
        return None

    # ------------------------------------------------------------------ WebSocket side
    async def _handler(self, websocket) -> None:
        import websockets

        if self._open >= self.max_connections:  # handshakes that passed the check together
            await websocket.close(code=1013, reason="server busy: too many connections; try again later")
            return
        self._open += 1
        conn = _Connection(self.action_spec, websocket.remote_address)
        log.info("connection %d from %s opened", conn.id, websocket.remote_address)
        try:
            await websocket.send(self._metadata_frame)
            while True:
                frame = await websocket.recv()
                start = time.monotonic()
                answer = self._answer(conn, frame)
                del frame  # _answer drops it once decoded: a waiting request holds one copy of its images
                reply = await answer
                await websocket.send(reply)
                conn.prev_total_ms = (time.monotonic() - start) * 1000
        except websockets.ConnectionClosed as exc:
            log.info("connection %d from %s closed (%s)", conn.id, conn.address, exc.rcvd or "no close frame")
        except Exception as exc:  # this client only: tell it why, close 1011, keep serving the others
            message = _describe(exc)
            log.warning("connection %d from %s: %s", conn.id, conn.address, message)
            if not isinstance(exc, VlaBenchError):
                log.warning("%s", "".join(traceback.format_exception(exc)))
            try:
                await websocket.send(message)
                await websocket.close(code=1011, reason="internal error; message in previous frame")
            except websockets.ConnectionClosed:
                pass
        finally:
            self._open -= 1
            self._end_session(conn)

    async def _answer(self, conn: _Connection, frame: Any) -> bytes:
        if isinstance(frame, str):
            raise P.ProtocolError("expected a binary msgpack frame, got a text frame")
        msg = P.unpackb(frame)
        del frame
        if not isinstance(msg, dict):
            raise P.ProtocolError(f"a frame must be a msgpack map, got {type(msg).__name__}")
        loop = asyncio.get_running_loop()
        if P.CTRL in msg:
            ack = await loop.run_in_executor(self._executor, self._control, conn, msg)
            return P.packb({P.ACK: ack})
        obs = P.observation_from_wire(msg, self.obs_map)
        reset = bool(msg.get("reset", False))
        del msg  # the images are copied into obs; the decoded frame goes now, not after the batch
        t0 = time.monotonic()
        if reset or conn.session is None:
            conn.episode = self._synthetic_episode(conn, obs.instruction)
            await loop.run_in_executor(self._executor, self._start_session, conn)
        fut = loop.create_future()
        self.batcher.submit(fut, 0, conn.sid, obs)
        if self._drain_task is None or self._drain_task.done():
            self._drain_task = asyncio.ensure_future(self._drain())
        kind, payload = await fut
        if kind == "error":
            raise RuntimeError(payload[1])
        actions = conn.action_spec.validate(payload)
        timing = {"infer_ms": (time.monotonic() - t0) * 1000}
        if conn.prev_total_ms is not None:
            timing["prev_total_ms"] = conn.prev_total_ms
        return P.packb({"actions": actions, "server_timing": timing})

    async def _drain(self) -> None:
        """Run batches while requests wait: one ``act_batch`` at a time on the worker thread."""
        loop = asyncio.get_running_loop()

        async def compute(batch):
            self._busy_since = time.monotonic()  # for /healthz
            try:
                replies = await loop.run_in_executor(self._executor, self.batcher.compute, batch)
            finally:
                self._busy_since = None
            if any(kind == "action" for _, _, kind, _ in replies):
                self._last_ok = time.monotonic()
            return replies

        await drain(self.batcher, compute)

    # ------------------------------------------------------------------ sessions
    def _control(self, conn: _Connection, msg: dict) -> str:
        kind = msg[P.CTRL]
        if kind == "episode_start":
            if msg.get("action_spec") is not None:
                if not isinstance(msg["action_spec"], dict):
                    raise P.ProtocolError("episode_start: action_spec must be a map "
                                          f"(dim, low, high, ...), got {type(msg['action_spec']).__name__}")
                try:
                    conn.action_spec = P.action_spec_from_dict(msg["action_spec"])
                except (TypeError, ValueError, KeyError) as exc:
                    raise P.ProtocolError(f"episode_start: bad action_spec: {exc}") from None
            episode = msg.get("episode")
            if isinstance(episode, dict):
                try:
                    conn.episode = EpisodeSpec.from_dict(episode)
                except TypeError as exc:
                    raise P.ProtocolError(f"bad episode in episode_start: {exc}") from exc
            else:
                conn.episode = self._synthetic_episode(conn, str(msg.get("__task__", "")),
                                                       str(msg.get("__episode_id__", "")))
            self._start_session(conn)
            return "episode_start"
        if kind == "episode_end":
            return "episode_end"
        return "ignored"

    def _synthetic_episode(self, conn: _Connection, task: str, episode_id: str = "") -> EpisodeSpec:
        conn.episodes += 1
        return EpisodeSpec(suite="remote", split="remote", episode_id=episode_id or f"c{conn.id}-{conn.episodes}",
                           index=conn.episodes - 1, task=task, subtasks=(task,), seed=0, instructions=(task,))

    def _start_session(self, conn: _Connection) -> None:
        """A new episode for this connection only (worker thread): its own session, reset once."""
        session = Session(conn.sid, conn.episode, conn.action_spec)
        self.policy.reset(session)
        conn.session = session
        self.batcher.sessions[conn.sid] = session

    def _end_session(self, conn: _Connection) -> None:
        if conn.session is not None:
            self.batcher.sessions.pop(conn.sid, None)
            self.batcher.pending = [p for p in self.batcher.pending if p[2] != conn.sid]
            try:
                self.policy.end(conn.session)
            except Exception:
                pass
            conn.session = None


def _describe(exc: BaseException) -> str:
    """One line for the client; the traceback (paths of this machine) stays in the server's log."""
    if isinstance(exc, VlaBenchError):  # bad input or bad action: the message says it all
        return f"{type(exc).__name__}: {exc}".splitlines()[0]
    return f"policy error: {type(exc).__name__}: {exc}".splitlines()[0]


def _host_in_url(host: str) -> str:
    """An IPv6 address in brackets (``ws://[::1]:8000``), anything else as it is."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def _address(remote: Any) -> str:
    """The client's IP address (the key guard counts per address, not per port)."""
    if isinstance(remote, (tuple, list)) and remote:
        return str(remote[0])
    return str(remote)


def is_loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(policy: Any, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
          metadata: dict[str, Any] | None = None, action_spec: ActionSpec | None = None,
          obs_map: dict[str, str] | None = None, allow_no_key: bool = False, **limits: Any) -> None:
    """Serve ``policy`` until interrupted. Prints ``serving <policy> on ws://host:port`` once bound. A
    non-loopback ``host`` without ``api_key`` is refused unless ``allow_no_key``."""
    check_exposure(host, api_key, allow_no_key)
    server = PolicyServer(policy, host, port, api_key, metadata, action_spec, obs_map, announce=True, **limits)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass


def check_exposure(host: str, api_key: str | None, allow_no_key: bool = False) -> None:
    if is_loopback(host) or api_key:
        return
    if not allow_no_key:
        raise VlaBenchError(f"refusing to serve on {host} without an API key: anyone who can reach it could use "
                            "the policy. Set $VLA_BENCH_API_KEY or pass --api-key-file FILE (clients pass "
                            "api_key), serve on 127.0.0.1, or pass --allow-no-key if this network is yours alone")
    log.warning("serving on %s without an API key (--allow-no-key): anyone who can reach it can use the policy",
                host)


# ------------------------------------------------------------------ CLI

def add_serve_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--policy", required=True, help="registered policy name or module:attr")
    parser.add_argument("--policy-arg", action="append", default=[], metavar="K=V",
                        help="policy constructor option (repeatable)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port)")
    parser.add_argument("--api-key", default=None,
                        help="require 'Authorization: Api-Key KEY'; visible to every user in ps, so prefer "
                             "$VLA_BENCH_API_KEY (the default) or --api-key-file")
    parser.add_argument("--api-key-file", metavar="FILE", help="read the API key from FILE (first line)")
    parser.add_argument("--allow-no-key", action="store_true",
                        help="serve on a non-loopback address without an API key (refused otherwise)")
    parser.add_argument("--action-dim", type=int, default=None,
                        help="action size for clients that send no action spec (default: LIBERO's 7, [-1, 1])")
    parser.add_argument("--obs-key", action="append", default=[], metavar="WIRE=TARGET",
                        help="map an openpi observation key, e.g. observation/image=images/rgb_static")
    parser.add_argument("--metadata", action="append", default=[], metavar="K=V",
                        help="extra entry of the metadata sent on connect (repeatable)")
    parser.add_argument("--max-batch", type=int, default=8, help="largest batch across connections (default 8)")
    parser.add_argument("--max-wait-ms", type=float, default=2.0,
                        help="longest a request waits for other connections' requests (default 2 ms)")
    parser.add_argument("--max-frame-mb", type=float, default=16.0,
                        help="largest frame accepted, in MB (default 16: four 640x480 images and change)")
    parser.add_argument("--hung-after", type=float, default=300.0,
                        help="/healthz reports the policy hung when one call runs longer (seconds)")
    parser.add_argument("--max-connections", type=int, default=32,
                        help="connections open at once; more get HTTP 503 (default 32)")
    parser.add_argument("--max-queue", type=int, default=1,
                        help="frames buffered per connection beyond the one being answered; then reading "
                             "that socket pauses (default 1)")
    parser.add_argument("--max-key-failures", type=int, default=5,
                        help="wrong API keys from one address within a minute before it is locked out (default 5)")
    parser.add_argument("--lockout-s", type=float, default=60.0,
                        help="how long such an address is refused with HTTP 429 (default 60 s)")
    return parser


def api_key_from(args: argparse.Namespace) -> str | None:
    """The key from --api-key-file, --api-key (warned about: ps shows it) or $VLA_BENCH_API_KEY."""
    if args.api_key_file:
        try:
            text = open(args.api_key_file, encoding="utf-8").read()
        except OSError as exc:
            raise VlaBenchError(f"cannot read --api-key-file {args.api_key_file}: {exc.strerror or exc}") from None
        key = text.splitlines()[0].strip() if text.strip() else ""
        if not key:
            raise VlaBenchError(f"--api-key-file {args.api_key_file} is empty")
        return key
    if args.api_key:
        log.warning("--api-key on the command line is visible to every user of this machine (ps, /proc); "
                    "set $VLA_BENCH_API_KEY or pass --api-key-file FILE instead")
        return args.api_key
    return os.environ.get("VLA_BENCH_API_KEY") or None


def serve_main(args: argparse.Namespace) -> int:
    from vla_bench.registry import make_policy, parse_options, secret_options

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    key = api_key_from(args)
    check_exposure(args.host, key, args.allow_no_key)  # before the policy loads: a refusal costs nothing
    policy = make_policy(args.policy, **parse_options(args.policy_arg, "policy option",
                                                      secret_options("policy", args.policy)))
    spec = None
    if args.action_dim is not None:
        if args.action_dim < 1:
            raise VlaBenchError(f"--action-dim must be >= 1, got {args.action_dim}")
        spec = ActionSpec(dim=args.action_dim, low=(-1.0,) * args.action_dim, high=(1.0,) * args.action_dim)
    obs_map = {}
    for item in args.obs_key:  # not parse_options: openpi keys keep their '-' and '/'
        wire, sep, target = item.partition("=")
        if not sep or not wire or not target:
            raise VlaBenchError(f"bad --obs-key {item!r}: write it as WIRE_KEY=TARGET, e.g. "
                                "observation/image=images/agentview")
        obs_map[wire] = target
    if not 0 <= args.port <= 65535:
        raise VlaBenchError(f"--port must be in 0..65535, got {args.port}")
    serve(policy, args.host, args.port, key, parse_options(args.metadata, "--metadata"), spec, obs_map,
          allow_no_key=args.allow_no_key, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
          max_frame_mb=args.max_frame_mb, hung_after=args.hung_after, max_connections=args.max_connections,
          max_queue=args.max_queue, max_key_failures=args.max_key_failures, lockout_s=args.lockout_s)
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    parser = add_serve_arguments(argparse.ArgumentParser(prog="python -m vla_bench.adapters.remote.server"))
    try:
        return serve_main(parser.parse_args(argv))
    except VlaBenchError as exc:
        print(f"error: {exc}")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
