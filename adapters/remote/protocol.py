"""The openpi wire format (msgpack + NumPy over WebSocket binary frames) and vla-bench's additions to it.

Byte-compatible with ``openpi_client.msgpack_numpy``: an array is the map
``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": [..]}`` and a NumPy scalar is
``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``, keys in that order. Object, void and
complex dtypes are refused both ways (object arrays would need pickle).

vla-bench additions (all optional; a plain openpi client or server never sees them unless it asks):

* Server metadata carries ``"vla_bench": {"protocol": 1, "episode_control": True, ...}``.
* Episode control frames, the same shape as the ``__ctrl__`` frames some openpi forks use::

      {"__ctrl__": "episode_start", "__experiment__": suite, "__task__": task, "__episode_id__": id,
       "episode": EpisodeSpec.to_dict(), "action_spec": {ActionSpec fields}}   -> {"__ack__": "episode_start"}
      {"__ctrl__": "episode_end", "__success__": bool}                          -> {"__ack__": "episode_end"}

  The client sends ``episode_start`` on every ``Policy.reset`` and again after a reconnect, so the server
  calls ``policy.reset(episode, action_spec)``. A client that sends no control frames (openpi's
  ``WebsocketClientPolicy``) gets a reset with the server's default action spec before its first
  observation, and again whenever an observation carries ``"reset": True``.
* Observations in the native layout (``"images"`` is a map) carry a whole ``Observation``; see
  ``NATIVE_KEYS``. Otherwise the openpi layout applies (``observation/image``, ``observation/wrist_image``,
  ``observation/state``, ``prompt``, as openpi's LIBERO example sends).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import msgpack
import numpy as np

from vla_bench.types import ActionSpec, Observation, VlaBenchError

PROTOCOL_VERSION = 1
CTRL, ACK = "__ctrl__", "__ack__"
NATIVE_KEYS = ("images", "proprio", "instruction", "state", "depth", "subtask", "subtask_index", "step",
               "privileged")
_REFUSED_KINDS = ("V", "O", "c")


class ProtocolError(VlaBenchError):
    """A frame that does not follow the protocol (bad msgpack, bad array map, wrong-shaped observation)."""


# ------------------------------------------------------------------------------------------ msgpack-numpy

def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dtype, shape, data = np.dtype(obj[b"dtype"]), tuple(obj[b"shape"]), obj[b"data"]
        except (KeyError, TypeError) as exc:
            raise ProtocolError(f"malformed array map: {exc}") from exc
        if dtype.kind in _REFUSED_KINDS:
            raise ProtocolError(f"refused array dtype {dtype} (object, void and complex are not allowed)")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise ProtocolError(f"array map: {len(data)} bytes do not fill shape {shape} of {dtype}")
        return np.ndarray(buffer=data, dtype=dtype, shape=shape)
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _REFUSED_KINDS:
            raise ProtocolError(f"refused scalar dtype {dtype}")
        return dtype.type(obj[b"data"])
    return obj


Packer = functools.partial(msgpack.Packer, default=_pack_default)
packb = functools.partial(msgpack.packb, default=_pack_default)


def unpackb(data: bytes) -> Any:
    """Decode one frame; any malformation becomes a ProtocolError naming it."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook)
    except ProtocolError:
        raise
    except Exception as exc:
        raise ProtocolError(f"frame is not valid msgpack-numpy: {type(exc).__name__}: {exc}") from exc


# ------------------------------------------------------------------------------------------ spec helpers

def action_spec_to_dict(spec: ActionSpec) -> dict[str, Any]:
    d = dataclasses.asdict(spec)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def action_spec_from_dict(d: dict[str, Any]) -> ActionSpec:
    known = {f.name for f in dataclasses.fields(ActionSpec)}
    try:
        kw = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in d.items() if k in known}
        return ActionSpec(**kw)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"bad action_spec in episode_start: {exc}") from exc


# LIBERO's action space: what a plain openpi client most likely drives when it sends no action spec.
LIBERO_ACTION_SPEC = ActionSpec(
    dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, names=("x", "y", "z", "rx", "ry", "rz", "gripper"),
    gripper_index=6, gripper_convention="-1 open, +1 close", gripper_open=-1.0, frame="world",
)


def plain(obj: Any) -> Any:
    """Make metadata msgpack-safe: tuples -> lists, unknown objects -> their repr."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return plain(dataclasses.asdict(obj))
    if obj is None or isinstance(obj, (bool, int, float, str, bytes, np.ndarray, np.generic)):
        return obj
    return repr(obj)


# ------------------------------------------------------------------------------------------ observations

# openpi's LIBERO example keys -> Observation fields (server side, for clients in the openpi layout).
OPENPI_LIBERO_TO_OBS = {
    "observation/image": "images/agentview",
    "observation/wrist_image": "images/robot0_eye_in_hand",
    "observation/state": "proprio",
    "prompt": "instruction",
}
# Observation fields -> openpi keys (client side). ``images/@0`` is the first camera, ``images/@wrist`` the
# first camera whose name says wrist/hand/gripper (else the second camera).
OBS_TO_OPENPI_LIBERO = {
    "observation/image": "images/@0",
    "observation/wrist_image": "images/@wrist",
    "observation/state": "proprio",
    "prompt": "instruction",
}
_WRIST_WORDS = ("wrist", "hand", "gripper")


def _image(key: str, value: Any) -> np.ndarray:
    arr = value if isinstance(value, np.ndarray) else np.asarray(value)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ProtocolError(
            f"observation key {key!r} must be a uint8 (H, W, 3) image, got {arr.dtype} {tuple(arr.shape)}")
    return np.array(arr)  # writable copy: frames decode into read-only buffers


def _vector(key: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"observation key {key!r} must be numeric: {exc}") from exc
    if arr.ndim > 1:
        raise ProtocolError(f"observation key {key!r} must be a 1-D vector, got shape {tuple(arr.shape)}")
    return arr.reshape(-1)


def _array(key: str, value: Any) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        raise ProtocolError(f"observation key {key!r} must be a numeric array, got {type(value).__name__}")
    return np.array(value)


def _text(key: str, value: Any) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        raise ProtocolError(f"observation key {key!r} must be a string, got {type(value).__name__}")
    return value


def _assign(fields: dict[str, Any], target: str, key: str, value: Any) -> None:
    group, _, name = target.partition("/")
    if group == "images" and name:
        fields["images"][name] = _image(key, value)
    elif group == "depth" and name:
        fields["depth"][name] = _array(key, value)
    elif group == "state" and name:
        fields["state"][name] = _array(key, value)
    elif target == "proprio":
        fields["proprio"] = _vector(key, value)
    elif target in ("instruction", "subtask"):
        fields[target] = _text(key, value)
    elif target in ("step", "subtask_index"):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
            raise ProtocolError(f"observation key {key!r} must be an integer, got {type(value).__name__}")
        fields[target] = int(value)
    else:
        raise VlaBenchError(f"observation mapping target {target!r} is not one of images/<cam>, depth/<cam>, "
                            "state/<name>, proprio, instruction, subtask, subtask_index, step")


def check_target(target: str) -> str:
    """Raise VlaBenchError unless ``target`` names an Observation field (server-side obs_map values)."""
    group, _, name = target.partition("/")
    if (group in ("images", "depth", "state") and name) or target in (
            "proprio", "instruction", "subtask", "subtask_index", "step"):
        return target
    raise VlaBenchError(f"observation mapping target {target!r} is not one of images/<cam>, depth/<cam>, "
                        "state/<name>, proprio, instruction, subtask, subtask_index, step")


def _empty_fields() -> dict[str, Any]:
    return {"images": {}, "depth": {}, "state": {}, "proprio": np.zeros(0), "instruction": ""}


def observation_from_wire(msg: Any, obs_map: dict[str, str] | None = None) -> Observation:
    """Build an Observation from a received frame (native layout or openpi layout)."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"an observation frame must be a map, got {type(msg).__name__}")
    fields = _empty_fields()
    if isinstance(msg.get("images"), dict):  # native layout
        for group in ("images", "depth", "state"):
            sub = msg.get(group) or {}
            if not isinstance(sub, dict):
                raise ProtocolError(f"observation key {group!r} must be a map of arrays")
            for name, value in sub.items():
                _assign(fields, f"{group}/{name}", f"{group}/{name}", value)
        for key in ("proprio", "instruction", "subtask", "subtask_index", "step"):
            if msg.get(key) is not None:
                _assign(fields, key, key, msg[key])
        priv = msg.get("privileged")
        if priv is not None and not isinstance(priv, dict):
            raise ProtocolError("observation key 'privileged' must be a map")
        fields["privileged"] = priv
        return Observation(**fields)
    mapping = OPENPI_LIBERO_TO_OBS if obs_map is None else obs_map
    for key, value in msg.items():
        if not isinstance(key, str) or key == "reset":
            continue
        if key in mapping:
            _assign(fields, mapping[key], key, value)
        elif key.startswith("observation/"):  # unmapped openpi keys: images by shape, else named state
            name = key[len("observation/"):]
            is_img = isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim == 3
            _assign(fields, f"{'images' if is_img else 'state'}/{name}", key, value)
        elif isinstance(value, np.ndarray):
            fields["state"][key] = _array(key, value)
    return Observation(**fields)


def _pick_camera(images: dict[str, np.ndarray], which: str) -> tuple[str, np.ndarray] | None:
    names = list(images)
    if which.startswith("@"):
        if which == "@wrist":
            hits = [n for n in names if any(w in n.lower() for w in _WRIST_WORDS)]
            pick = hits[0] if hits else (names[1] if len(names) > 1 else None)
        else:
            try:
                i = int(which[1:])
            except ValueError:
                raise VlaBenchError(f"camera selector {which!r}: use a name, @<index> or @wrist") from None
            pick = names[i] if i < len(names) else None
        return (pick, images[pick]) if pick is not None else None
    return (which, images[which]) if which in images else None


def select_source(obs: Observation, source: str) -> Any:
    """Read ``source`` (images/<cam>|@i|@wrist, depth/<cam>, state/<name>, proprio, instruction, ...) from obs;
    raise VlaBenchError naming what is missing."""
    group, _, name = source.partition("/")
    if group in ("images", "depth") and name:
        found = _pick_camera(getattr(obs, group), name)
        if found is None:
            raise VlaBenchError(f"observation mapping {source!r}: the observation has cameras "
                                f"{sorted(getattr(obs, group))}; none matches")
        return found[1]
    if group == "state" and name:
        if name not in obs.state:
            raise VlaBenchError(f"observation mapping {source!r}: no state {name!r} (have {sorted(obs.state)})")
        return obs.state[name]
    if source in ("proprio", "instruction", "subtask", "subtask_index", "step"):
        return getattr(obs, source)
    raise VlaBenchError(f"observation mapping source {source!r} is not one of images/<cam>, images/@<i>, "
                        "images/@wrist, depth/<cam>, state/<name>, proprio, instruction, subtask, step")
