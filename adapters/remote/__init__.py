"""Remote policies over openpi's WebSocket protocol: ``PolicyServer``/``serve`` and ``RemotePolicy``.

The frames are described in ``protocol.py``; ``vla-bench serve`` is ``server.add_serve_command``.
"""
from __future__ import annotations

_EXPORTS = {
    "RemotePolicy": "client", "RemotePolicyError": "client",
    "PolicyServer": "server", "serve": "server", "add_serve_command": "server", "serve_main": "server",
    "packb": "protocol", "unpackb": "protocol", "ProtocolError": "protocol",
}


def __getattr__(name: str):  # lazy: listing policies must not import websockets
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(name)
