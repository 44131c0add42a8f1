"""Serve any vla-bench Policy over openpi's WebSocket protocol (see protocol.py for the frames).

``serve(policy, host="127.0.0.1", port=8000)`` blocks; ``PolicyServer(...).start()`` runs it in a background
thread (tests, benchmarks). CLI: ``vla-bench serve --policy NAME [--policy-arg k=v ...]``.

One policy object serves every client. Policy calls run one at a time on a worker thread, so the event
loop keeps answering ``/healthz``, pings and other clients while a model computes. The policy is reset for
a connection (``episode_start``, the first observation of a plain openpi client, ``"reset": True``) and
again whenever another connection used it in between, so interleaved clients never share episode state.
Any error (bad frame, wrong-shaped observation, policy exception, invalid action) is sent to that client
as a text frame and its connection is closed with code 1011; the server goes on.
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

from vla_bench.types import ActionSpec, EpisodeSpec, VlaBenchError

from . import protocol as P

log = logging.getLogger("vla_bench.remote.server")


class _Connection:
    ids = itertools.count(1)

    def __init__(self, default_spec: ActionSpec):
        self.id = next(self.ids)
        self.episode: EpisodeSpec | None = None
        self.action_spec = default_spec
        self.episodes = 0
        self.pending_reset = True
        self.prev_total_ms: float | None = None


class PolicyServer:
    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
                 metadata: dict[str, Any] | None = None, action_spec: ActionSpec | None = None,
                 obs_map: dict[str, str] | None = None, announce: bool = False):
        self.announce = announce
        self.policy, self.host, self.port, self.api_key = policy, host, port, api_key or None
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
        self._owner: _Connection | None = None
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
        return f"ws://{self.host}:{self.port}"

    async def _main(self) -> None:
        import websockets.asyncio.server as ws_server

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        try:
            server = await ws_server.serve(self._handler, self.host, self.port, compression=None,
                                           max_size=None, process_request=self._process_request)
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
    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    # ------------------------------------------------------------------ WebSocket side
    async def _handler(self, websocket) -> None:
        import websockets

        conn = _Connection(self.action_spec)
        log.info("connection %d from %s opened", conn.id, websocket.remote_address)
        try:
            await websocket.send(self._metadata_frame)
            while True:
                frame = await websocket.recv()
                start = time.monotonic()
                reply = await self._answer(conn, frame)
                await websocket.send(reply)
                conn.prev_total_ms = (time.monotonic() - start) * 1000
        except websockets.ConnectionClosed:
            log.info("connection %d closed", conn.id)
        except Exception as exc:  # this client only: tell it why, close 1011, keep serving the others
            message = _describe(exc)
            log.warning("connection %d: %s", conn.id, message.splitlines()[0])
            try:
                await websocket.send(message)
                await websocket.close(code=1011, reason="internal error; message in previous frame")
            except websockets.ConnectionClosed:
                pass
        finally:
            if self._owner is conn:
                self._owner = None

    async def _answer(self, conn: _Connection, frame: Any) -> bytes:
        if isinstance(frame, str):
            raise P.ProtocolError("expected a binary msgpack frame, got a text frame")
        msg = P.unpackb(frame)
        if not isinstance(msg, dict):
            raise P.ProtocolError(f"a frame must be a msgpack map, got {type(msg).__name__}")
        loop = asyncio.get_running_loop()
        if P.CTRL in msg:
            ack = await loop.run_in_executor(self._executor, self._control, conn, msg)
            return P.packb({P.ACK: ack})
        obs = P.observation_from_wire(msg, self.obs_map)
        reset = bool(msg.get("reset", False))
        t0 = time.monotonic()
        actions = await loop.run_in_executor(self._executor, self._act, conn, obs, reset)
        timing = {"infer_ms": (time.monotonic() - t0) * 1000}
        if conn.prev_total_ms is not None:
            timing["prev_total_ms"] = conn.prev_total_ms
        return P.packb({"actions": actions, "server_timing": timing})

    # ------------------------------------------------------------------ policy calls (worker thread)
    def _control(self, conn: _Connection, msg: dict) -> str:
        kind = msg[P.CTRL]
        if kind == "episode_start":
            if msg.get("action_spec") is not None:
                conn.action_spec = P.action_spec_from_dict(msg["action_spec"])
            episode = msg.get("episode")
            if isinstance(episode, dict):
                try:
                    conn.episode = EpisodeSpec.from_dict(episode)
                except TypeError as exc:
                    raise P.ProtocolError(f"bad episode in episode_start: {exc}") from exc
            else:
                conn.episode = self._synthetic_episode(conn, str(msg.get("__task__", "")),
                                                       str(msg.get("__episode_id__", "")))
            self._reset(conn)
            return "episode_start"
        if kind == "episode_end":
            return "episode_end"
        return "ignored"

    def _synthetic_episode(self, conn: _Connection, task: str, episode_id: str = "") -> EpisodeSpec:
        conn.episodes += 1
        return EpisodeSpec(suite="remote", split="remote", episode_id=episode_id or f"c{conn.id}-{conn.episodes}",
                           index=conn.episodes - 1, task=task, subtasks=(task,), seed=0, instructions=(task,))

    def _reset(self, conn: _Connection) -> None:
        self.policy.reset(conn.episode, conn.action_spec)
        self._owner, conn.pending_reset = conn, False

    def _act(self, conn: _Connection, obs, reset: bool):
        if reset or conn.episode is None:
            conn.episode = self._synthetic_episode(conn, obs.instruction)
            conn.pending_reset = True
        if conn.pending_reset or self._owner is not conn:
            self._reset(conn)
        return conn.action_spec.validate(self.policy.act(obs))


def _describe(exc: BaseException) -> str:
    if isinstance(exc, VlaBenchError):  # bad input or bad action: the message says it all
        return f"{type(exc).__name__}: {exc}"
    return "policy error:\n" + "".join(traceback.format_exception(exc))


def serve(policy: Any, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
          metadata: dict[str, Any] | None = None, action_spec: ActionSpec | None = None,
          obs_map: dict[str, str] | None = None) -> None:
    """Serve ``policy`` until interrupted. Prints ``serving <policy> on ws://host:port`` once bound."""
    server = PolicyServer(policy, host, port, api_key, metadata, action_spec, obs_map, announce=True)
    _warn_if_exposed(host, server.api_key)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass


def _warn_if_exposed(host: str, api_key: str | None) -> None:
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not api_key:
        log.warning("serving on %s without an API key: anyone who can reach this address can use the policy",
                    host)


# ------------------------------------------------------------------ CLI

def add_serve_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--policy", required=True, help="registered policy name or module:attr")
    parser.add_argument("--policy-arg", action="append", default=[], metavar="K=V",
                        help="policy constructor option (repeatable)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port)")
    parser.add_argument("--api-key", default=os.environ.get("VLA_BENCH_API_KEY"),
                        help="require 'Authorization: Api-Key KEY' (default $VLA_BENCH_API_KEY)")
    parser.add_argument("--action-dim", type=int, default=None,
                        help="action size for clients that send no action spec (default: LIBERO's 7, [-1, 1])")
    parser.add_argument("--obs-key", action="append", default=[], metavar="WIRE=TARGET",
                        help="map an openpi observation key, e.g. observation/image=images/rgb_static")
    parser.add_argument("--metadata", action="append", default=[], metavar="K=V",
                        help="extra entry of the metadata sent on connect (repeatable)")
    return parser


def add_serve_command(subparsers) -> argparse.ArgumentParser:
    """Register ``serve`` on an argparse subparsers object; the parser's ``func`` is ``serve_main``."""
    parser = subparsers.add_parser("serve", help="serve a policy over the openpi WebSocket protocol")
    add_serve_arguments(parser)
    parser.set_defaults(func=serve_main)
    return parser


def serve_main(args: argparse.Namespace) -> int:
    from vla_bench.registry import make_policy, parse_options

    policy = make_policy(args.policy, **parse_options(args.policy_arg, "policy option"))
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
    serve(policy, args.host, args.port, args.api_key, parse_options(args.metadata, "--metadata"), spec, obs_map)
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
