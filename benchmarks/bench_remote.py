"""Round-trip time of one inference over loopback for a LIBERO-sized observation (two 224x224 RGB uint8
images, an 8-d state, a prompt) with a no-op policy behind our server (a separate process), for our client
and openpi-client's ``WebsocketClientPolicy`` in the same run. Target: median <= 2 ms.

    python benchmarks/bench_remote.py [--requests 500] [--rounds 5] [--chunk 10]

Prints a markdown table. Clients take turns in rounds so drift on a shared machine hits them alike.
"""
from __future__ import annotations

import argparse
import http.client
import os
import platform
import socket
import subprocess
import sys
import time
import warnings

import numpy as np


def _serve(port: int, chunk: int) -> None:
    from vla_bench.adapters.remote.server import serve
    from vla_bench.policy import BasePolicy

    class Noop(BasePolicy):
        name = "noop"

        def act(self, obs):
            return np.zeros((chunk, self.action_spec.dim))

    serve(Noop(), "127.0.0.1", port)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(port: int, proc: subprocess.Popen, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited with {proc.returncode}")
        try:
            h = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
            h.request("GET", "/healthz")
            if h.getresponse().status == 200:
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit("server did not come up")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=500, help="timed requests per client (split over rounds)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=10, help="actions per reply (openpi LIBERO models: 10)")
    ap.add_argument("--serve", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve is not None:
        return _serve(args.serve, args.chunk)

    from vla_bench.adapters.remote import protocol as P
    from vla_bench.adapters.remote.client import RemotePolicy
    from vla_bench.types import EpisodeSpec, Observation

    port = _free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(port), "--chunk", str(args.chunk)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_healthy(port, proc)
        url = f"ws://127.0.0.1:{port}"
        rng = np.random.default_rng(0)
        img, wrist = (rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2))
        state = rng.normal(size=8)
        prompt = "put both the alphabet soup and the tomato sauce in the basket"
        raw = {"observation/image": img, "observation/wrist_image": wrist, "observation/state": state,
               "prompt": prompt}
        obs = Observation(images={"agentview": img, "robot0_eye_in_hand": wrist}, proprio=state,
                          instruction=prompt)
        episode = EpisodeSpec(suite="libero", split="libero_10", episode_id="bench", index=0, task=prompt,
                              subtasks=(prompt,), seed=7, instructions=(prompt,))

        ours_raw = RemotePolicy(url)
        ours_native = RemotePolicy(url)
        ours_native.reset(episode, P.LIBERO_ACTION_SPEC)
        ours_openpi = RemotePolicy(url, obs_map="openpi")
        ours_openpi.reset(episode, P.LIBERO_ACTION_SPEC)
        clients = {
            "vla-bench RemotePolicy.infer(dict), openpi keys": lambda: ours_raw.infer(raw),
            "vla-bench RemotePolicy.act(Observation), native layout": lambda: ours_native.act(obs),
            "vla-bench RemotePolicy.act(Observation), openpi layout": lambda: ours_openpi.act(obs),
        }
        note = ""
        try:
            from openpi_client.websocket_client_policy import WebsocketClientPolicy

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                op = WebsocketClientPolicy(url)
            clients["openpi-client WebsocketClientPolicy.infer(dict)"] = lambda: op.infer(raw)
        except ImportError:
            note = "openpi-client not installed: its row is missing (pip install --no-deps openpi-client)."

        times: dict[str, list[float]] = {k: [] for k in clients}
        server_ms: dict[str, list[float]] = {k: [] for k in clients}
        per_round = max(1, args.requests // args.rounds)
        for fn in clients.values():  # warm-up
            for _ in range(20):
                fn()
        for _ in range(args.rounds):
            for name, fn in clients.items():
                for _ in range(per_round):
                    t0 = time.perf_counter()
                    out = fn()
                    times[name].append((time.perf_counter() - t0) * 1000)
                    timing = out.get("server_timing") if isinstance(out, dict) else ours_native.last_server_timing
                    if timing:
                        server_ms[name].append(timing["infer_ms"])
        frame_kb = len(P.packb(raw)) / 1024
        print(f"## Remote policy round trip (loopback, {platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} cores, Python {platform.python_version()})\n")
        print(f"Observation: 2 x 224x224x3 uint8 + 8-d state + prompt ({frame_kb:.0f} KiB per frame); reply: "
              f"({args.chunk}, 7) float64 actions. No-op policy in a separate server process. "
              f"{per_round * args.rounds} timed requests per client, {args.rounds} interleaved rounds.\n")
        print("| client | median ms | p90 ms | mean ms | server infer_ms (median) | target median <= 2 ms |")
        print("|---|---:|---:|---:|---:|---|")
        for name, t in times.items():
            a = np.asarray(t)
            s = np.median(server_ms[name]) if server_ms[name] else float("nan")
            med = np.median(a)
            print(f"| {name} | {med:.3f} | {np.percentile(a, 90):.3f} | {a.mean():.3f} | {s:.3f} | "
                  f"{'met' if med <= 2 else 'missed'} |")
        if note:
            print(f"\n{note}")
    finally:
        proc.kill()
        proc.wait(timeout=10)


if __name__ == "__main__":
    main()
