"""Memory of ``vla-bench serve`` under clients that pipeline large frames (issue #29): N connections on
127.0.0.1 each send K frames of F MB as fast as TCP lets them, without waiting for replies, to a server whose
policy takes 50 ms per batch (so frames pile up). Prints the server's RSS before and its peak (sampled every
20 ms from /proc), and the bound the README states: ``max_connections x (max_queue + 2) x max_frame_mb``.

    python benchmarks/bench_serve_memory.py [--connections 30] [--frame-mb 15] [--frames 8] [-- SERVER ARGS]

e.g. ``-- --max-queue 4`` for the old per-connection buffer. Bounded: every client stops after K frames.
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def measure(connections: int = 30, frame_mb: float = 15.0, frames: int = 8, server_args: tuple[str, ...] = (),
            timeout: float = 120.0) -> dict:
    from websockets.sync.client import connect

    from vla_bench.adapters.remote import protocol as P

    port = _free_port()
    cmd = [sys.executable, "-m", "vla_bench.adapters.remote.server", "--policy", "vla_bench.testing:SyntheticModel",
           "--policy-arg", "base_ms=50", "--host", "127.0.0.1", "--port", str(port), *server_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "VLA_BENCH_API_KEY": ""})
    try:
        line = proc.stdout.readline()
        if "serving" not in line:
            raise RuntimeError(f"server did not start: {line!r}")
        time.sleep(0.5)
        base = rss_mb(proc.pid)
        side = int((frame_mb * 1e6 / 3) ** 0.5)
        frame = P.packb({"observation/image": np.zeros((side, side, 3), np.uint8), "prompt": "x",
                         "observation/state": np.zeros(8)})
        peak, stop, refused, answered = [base], threading.Event(), [0], [0]

        def sample():
            while not stop.is_set():
                peak.append(rss_mb(proc.pid))
                time.sleep(0.02)

        def client():
            try:
                with connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=30, close_timeout=5) as ws:
                    ws.recv(timeout=30)  # metadata
                    for _ in range(frames):
                        ws.send(frame)  # pipelined: no reply read before the next frame
                    for _ in range(frames):
                        ws.recv(timeout=timeout)
                        answered[0] += 1
            except Exception:
                refused[0] += 1

        t = threading.Thread(target=sample, daemon=True)
        t.start()
        threads = [threading.Thread(target=client, daemon=True) for _ in range(connections)]
        t0 = time.monotonic()
        for c in threads:
            c.start()
        for c in threads:
            c.join(timeout)
        stop.set()
        t.join()
        return {"connections": connections, "frame_mb": len(frame) / 1e6, "frames": frames,
                "base_rss_mb": base, "peak_rss_mb": max(peak), "seconds": time.monotonic() - t0,
                "answered": answered[0], "failed_connections": refused[0], "server_args": list(server_args)}
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def main() -> None:
    argv = sys.argv[1:]
    server_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connections", type=int, default=30)
    ap.add_argument("--frame-mb", type=float, default=15.0)
    ap.add_argument("--frames", type=int, default=8)
    a = ap.parse_args(argv)
    r = measure(a.connections, a.frame_mb, a.frames, tuple(server_args))
    print(f"{r['connections']} connections x {r['frames']} pipelined frames of {r['frame_mb']:.1f} MB "
          f"(server args: {' '.join(r['server_args']) or 'defaults'}): RSS {r['base_rss_mb']:.0f} MB idle, "
          f"peak {r['peak_rss_mb']:.0f} MB; {r['answered']} replies, {r['failed_connections']} connections failed, "
          f"{r['seconds']:.1f} s")


if __name__ == "__main__":
    main()
