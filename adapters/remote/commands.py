"""`vla-bench serve`: any registered policy over the openpi WebSocket protocol (registered in
``vla_bench.registry``). The parser needs no websockets; without the remote extra the command says so."""
from __future__ import annotations

from vla_bench.registry import Command
from vla_bench.types import VlaBenchError


def _arguments(p) -> None:
    try:
        from vla_bench.adapters.remote.server import add_serve_arguments
    except ImportError:
        p.set_defaults(serve_available=False)
        return
    add_serve_arguments(p)
    p.set_defaults(serve_available=True)


def _serve(args) -> int:
    if not getattr(args, "serve_available", False):
        raise VlaBenchError("`vla-bench serve` needs the remote extra: pip install -e '.[remote]'")
    from vla_bench.adapters.remote.server import serve_main

    return serve_main(args) or 0


SERVE = Command(help="serve a policy over the openpi-compatible WebSocket protocol", add_arguments=_arguments,
                run=_serve)
