"""``RemotePolicy``: evaluate whatever serves openpi's WebSocket protocol (``vla-bench serve``, openpi's
``serve_policy.py``, any compatible server) as a vla-bench Policy.

``vla-bench eval --policy remote --policy-arg url=ws://host:8000 --policy-arg actions_per_call=5``

Observation layout (``obs_map``):

* ``"auto"`` (default): ``"native"`` when the server says it speaks vla-bench's protocol, else ``"openpi"``.
* ``"native"``: the whole Observation (images, proprio, instruction, state, depth, subtask, step).
* ``"openpi"``: openpi's LIBERO keys: ``observation/image`` <- first camera, ``observation/wrist_image``
  <- the wrist camera, ``observation/state`` <- proprio, ``prompt`` <- instruction.
* a dict ``{wire_key: source}`` with sources ``images/<cam>``, ``images/@0``, ``images/@wrist``,
  ``depth/<cam>``, ``state/<name>``, ``proprio``, ``instruction``, ``subtask``, ``step``.

Images are resized to ``image_size`` on the client (``resize_with_pad`` like openpi's image_tools, or a
plain resize). The first ``actions_per_call`` actions of each reply are returned (openpi's LIBERO client
executes 5). A dropped connection is re-opened with exponential backoff for up to ``reconnect_timeout``
seconds (the episode is re-announced to the new server); no reply within ``timeout`` raises
``RemotePolicyError`` so the runner records that episode as an error and the run goes on.
"""
from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from vla_bench.policy import BasePolicy
from vla_bench.types import ActionSpec, EpisodeSpec, ErrorKind, Observation, VlaBenchError

from . import protocol as P
from ..common import resize_image


class RemotePolicyError(VlaBenchError):
    """The remote policy could not answer: unreachable, timed out, refused, or it reported an error."""


class RemoteUnavailable(RemotePolicyError):
    """The server is unreachable or silent: an infrastructure loss, not a policy failure."""

    error_kind = ErrorKind.SERVICE


class RemotePolicy(BasePolicy):
    name = "remote"
    secret_options = ("api_key",)  # recorded as <set>, masked on the command line

    def __init__(self, url: str = "ws://127.0.0.1:8000", api_key: str | None = None,
                 actions_per_call: int | None = None, image_size: int | list[int] | None = None,
                 resize_with_pad: bool = True, obs_map: str | dict[str, str] = "auto",
                 timeout: float = 60.0, connect_timeout: float = 30.0, reconnect_timeout: float = 60.0,
                 cameras: list[str] | None = None, trim_action_dim: bool = False, lazy: bool = False):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise VlaBenchError(f"remote policy: url must start with ws:// or wss://, got {url!r}")
        if actions_per_call is not None and (not isinstance(actions_per_call, int) or actions_per_call < 1):
            raise VlaBenchError(f"remote policy: actions_per_call must be a positive integer, got {actions_per_call!r}")
        if isinstance(obs_map, str) and obs_map not in ("auto", "native", "openpi"):
            raise VlaBenchError(f"remote policy: obs_map must be auto, native, openpi or a mapping, got {obs_map!r}")
        if not isinstance(obs_map, (str, dict)):
            raise VlaBenchError(f"remote policy: obs_map must be a preset name or a mapping, got {obs_map!r}")
        self.url, self.api_key = url, api_key or os.environ.get("VLA_BENCH_API_KEY") or None
        self.actions_per_call, self.obs_map = actions_per_call, obs_map
        self.image_hw = _image_hw(image_size)
        self.resize_with_pad, self.trim_action_dim = bool(resize_with_pad), bool(trim_action_dim)
        self.timeout, self.connect_timeout = float(timeout), float(connect_timeout)
        self.reconnect_timeout = float(reconnect_timeout)
        self._options["api_key"] = self.api_key  # also set from $VLA_BENCH_API_KEY; redacted in config()
        self._ws = None
        self._packer = P.Packer()
        self.server_metadata: dict[str, Any] = {}
        self._episode_frame: bytes | None = None
        self.cameras = tuple(cameras) if cameras is not None else None
        if not lazy:
            self._connect(time.monotonic() + self.connect_timeout)
            vb = self._vla_bench
            # a vla-bench server says what its policy needs: cameras, privileged state
            if cameras is None and vb.get("cameras") is not None:
                self.cameras = tuple(vb["cameras"])
            self.privileged = bool(vb.get("privileged", False))

    # ------------------------------------------------------------------ Policy API
    @property
    def _vla_bench(self) -> dict[str, Any]:
        vb = self.server_metadata.get("vla_bench")
        return vb if isinstance(vb, dict) else {}

    def config(self) -> dict[str, Any]:
        cfg = self.options()
        cfg["server_metadata"] = P.plain({k: v for k, v in self.server_metadata.items()
                                          if not isinstance(v, (bytes, np.ndarray))})
        return cfg

    def reset(self, episode: EpisodeSpec, action_spec: ActionSpec) -> None:
        super().reset(episode, action_spec)
        self._episode_frame = self._packer.pack({
            P.CTRL: "episode_start", "__experiment__": episode.suite, "__task__": episode.task,
            "__episode_id__": episode.episode_id, "episode": episode.to_dict(),
            "action_spec": P.action_spec_to_dict(action_spec),
        })
        if self._ws is None:
            self._connect(time.monotonic() + self.reconnect_timeout)
        elif self._vla_bench.get("episode_control"):
            self._request(self._episode_frame, "episode start")

    def act(self, obs: Observation) -> np.ndarray:
        reply = self.infer(self.encode(obs))
        if not isinstance(reply, dict) or "actions" not in reply:
            raise RemotePolicyError(f"server at {self.url} answered without an 'actions' entry: "
                                    f"{sorted(reply) if isinstance(reply, dict) else type(reply).__name__}")
        self.last_server_timing = reply.get("server_timing")
        actions = np.asarray(reply["actions"], dtype=np.float64)
        if actions.ndim == 1:
            actions = actions[None]
        spec = getattr(self, "action_spec", None)
        if self.trim_action_dim and spec is not None and actions.ndim == 2 and actions.shape[1] > spec.dim:
            actions = actions[:, : spec.dim]  # openpi's output transforms keep the first dims the same way
        return actions[: self.actions_per_call]

    def infer(self, msg: dict[str, Any]) -> Any:
        """Send one raw observation dict and return the decoded reply (openpi's ``infer``)."""
        try:
            frame = self._packer.pack(msg)
        except (TypeError, ValueError) as exc:
            raise RemotePolicyError(f"observation cannot be sent: {exc}") from exc
        return self._request(frame, "inference")

    def close(self) -> None:
        self._drop()

    # ------------------------------------------------------------------ observation encoding
    def _layout(self) -> str | dict[str, str]:
        if self.obs_map == "auto":
            return "native" if self._vla_bench.get("protocol") else "openpi"
        return self.obs_map

    def _img(self, image: np.ndarray) -> np.ndarray:
        if self.image_hw is None:
            return np.ascontiguousarray(image)
        return np.ascontiguousarray(resize_image(image, *self.image_hw, pad=self.resize_with_pad))

    def encode(self, obs: Observation) -> dict[str, Any]:
        layout = self._layout()
        if layout == "native":
            msg = {"images": {k: self._img(v) for k, v in obs.images.items()},
                   "proprio": np.asarray(obs.proprio, dtype=np.float64), "instruction": obs.instruction,
                   "state": {k: np.asarray(v) for k, v in obs.state.items()},
                   "depth": {k: np.asarray(v) for k, v in obs.depth.items()},
                   "subtask": obs.subtask, "subtask_index": int(obs.subtask_index), "step": int(obs.step)}
            if self.privileged and obs.privileged is not None:
                msg["privileged"] = obs.privileged
            return msg
        mapping = P.OBS_TO_OPENPI_LIBERO if layout == "openpi" else layout
        msg = {}
        for key, source in mapping.items():
            value = P.select_source(obs, str(source))
            if str(source).startswith("images/"):
                value = self._img(value)
            elif isinstance(value, np.ndarray) or str(source) == "proprio":
                value = np.asarray(value)
            msg[str(key)] = value
        return msg

    # ------------------------------------------------------------------ connection
    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass

    def _open(self):
        """One connection attempt; returns the connection or raises (OSError for 'not there yet')."""
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            ws = connect(self.url, compression=None, max_size=None, additional_headers=headers, proxy=None,
                         open_timeout=min(10.0, self.connect_timeout) or None, close_timeout=1,
                         **_LEGACY)
        except InvalidStatus as exc:
            status = exc.response.status_code
            if status in (401, 403):
                raise RemotePolicyError(f"server at {self.url} refused the connection (HTTP {status}): "
                                        "wrong or missing api_key") from exc
            body = (exc.response.body or b"").decode("utf-8", "replace").strip().splitlines()[:1]
            raise RemotePolicyError(f"server at {self.url} refused the WebSocket handshake (HTTP {status})"
                                    + (f": {body[0][:200]}" if body else "")) from exc
        try:
            first = ws.recv(timeout=self.timeout)
        except TimeoutError as exc:
            ws.close()
            raise RemotePolicyError(f"server at {self.url} sent no metadata within {self.timeout} s") from exc
        if isinstance(first, str):
            ws.close()
            raise RemotePolicyError(f"server at {self.url} sent an error instead of its metadata: {first}")
        meta = P.unpackb(first)
        self.server_metadata = meta if isinstance(meta, dict) else {}
        return ws

    def _connect(self, deadline: float) -> None:
        """Connect with exponential backoff until ``deadline``; re-announce the current episode."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

        delay, last = 0.05, None
        while True:
            try:
                self._ws = self._open()
                if self._episode_frame is not None and self._vla_bench.get("episode_control"):
                    self._send_recv(self._episode_frame, "episode start")
                return
            except RemotePolicyError:
                self._drop()
                raise
            except InvalidURI as exc:
                raise RemotePolicyError(f"remote policy: bad url {self.url!r}: {exc}") from exc
            except (OSError, ConnectionClosed, InvalidHandshake, EOFError) as exc:
                self._drop()
                last = exc
            if time.monotonic() + delay > deadline:
                raise RemoteUnavailable(f"server at {self.url} is unreachable (last error: "
                                        f"{type(last).__name__}: {last}); gave up after waiting") from last
            time.sleep(delay)
            delay = min(delay * 2, 2.0)

    def _send_recv(self, frame: bytes, what: str) -> Any:
        self._ws.send(frame)
        try:
            reply = self._ws.recv(timeout=self.timeout)
        except TimeoutError as exc:
            self._drop()  # a late reply must not be read as the answer to the next request
            raise RemoteUnavailable(f"{what}: no reply from {self.url} within {self.timeout} s") from exc
        if isinstance(reply, str):
            self._drop()
            raise RemotePolicyError(f"{what}: the server at {self.url} reported an error:\n{reply}")
        return P.unpackb(reply)

    def _request(self, frame: bytes, what: str) -> Any:
        """Send and wait for the reply; if the connection is gone, reconnect (backoff) and send again."""
        from websockets.exceptions import ConnectionClosed

        deadline = time.monotonic() + self.reconnect_timeout
        while True:
            if self._ws is None:
                self._connect(deadline)
                if frame is self._episode_frame and self._vla_bench.get("episode_control"):
                    return {P.ACK: "episode_start"}  # _connect has just announced it
            try:
                return self._send_recv(frame, what)
            except RemotePolicyError:
                raise
            except (ConnectionClosed, OSError) as exc:
                self._drop()
                if time.monotonic() > deadline:
                    raise RemoteUnavailable(f"{what}: lost the connection to {self.url}: {exc}") from exc


def _legacy_flag() -> dict[str, bool]:
    """websockets >= 15.1 wants ``legacy=True`` to keep ``connect()`` returning a plain connection."""
    import inspect

    from websockets.sync.client import connect

    return {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


_LEGACY = _legacy_flag()


def _image_hw(size: Any) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, int) and size > 0:
        return size, size
    if isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size):
        return int(size[0]), int(size[1])
    raise VlaBenchError(f"remote policy: image_size must be a positive int or [height, width], got {size!r}")
