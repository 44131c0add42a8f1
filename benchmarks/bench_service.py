"""The batched policy service (issue "one model, many env workers"), all ratios measured in one run.

1. A synthetic model whose batched call costs a + b*B (50 ms + 2 ms/item, sleeping, no CPU) served to 8
   CALVIN state-only env workers for a fixed time: policy calls/s with batching vs one call at a time
   (max_batch=1), at --max-wait-ms (default 20, the eval default). Target >= 5x.
2. Added latency of the service per request (p50) vs a direct in-process call, zero-cost policy, one env
   worker. Target <= 1 ms.
3. Ray backend vs local backend, same worker count, calvin-expert episodes/s. Target >= 0.95x.
4. UD-VLA tiny model: act_batch of 8 vs 8 calls of 1 (JD3P, CPU).

    python benchmarks/bench_service.py [--seconds 20] [--workers 8] [--episodes 8] [--skip-ray] [--skip-udvla]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np


def _env_loop(address, authkey, seconds, index, out, go):
    from vla_bench.episode import quiet_stdout
    from vla_bench.policy import Session
    from vla_bench.service import ServedPolicy
    from vla_bench.suite import EnvConfig
    from vla_bench.suites.calvin import CalvinSuite

    quiet_stdout()
    suite = CalvinSuite(num_sequences=16)
    env = suite.make_env(EnvConfig(cameras=()))
    policy = ServedPolicy(address, authkey)
    ep = suite.episodes("ABC_D")[index % 16]
    obs = env.reset(ep)
    session = Session.start(ep, env.action_spec, f"{os.getpid()}:")
    policy.reset(session)
    out.put("ready")
    go.wait()
    calls, t_end = 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        a = policy.act(session, obs)
        res = env.step(np.asarray(a)[0])
        obs = res.obs
        calls += 1
        if res.done:
            obs = env.reset(ep)
    out.put(calls)


def served_calls_per_s(workers: int, seconds: float, max_batch: int, max_wait_ms: float = 5) -> tuple[float, float]:
    from vla_bench.service import ServiceConfig, serve_forever

    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ServiceConfig(os.path.join(tmp, "p.sock"), os.urandom(16), max_batch=max_batch,
                            max_wait_ms=max_wait_ms)
        parent, child = ctx.Pipe()
        svc = ctx.Process(target=serve_forever, args=("vla_bench.testing:SyntheticModel",
                                                      {"base_ms": 50, "per_item_ms": 2}, cfg, child), daemon=True)
        svc.start()
        assert parent.recv()[0] == "ready"
        q, go = ctx.Queue(), ctx.Event()
        procs = [ctx.Process(target=_env_loop, args=(cfg.address, cfg.authkey, seconds, i, q, go))
                 for i in range(workers)]
        for p in procs:
            p.start()
        for _ in procs:
            assert q.get(timeout=300) == "ready"
        go.set()
        t0 = time.monotonic()
        calls = sum(q.get(timeout=seconds + 120) for _ in procs)
        wall = time.monotonic() - t0
        for p in procs:
            p.join()
        parent.send(None)
        svc.join(5)
    return calls / wall, wall


def added_latency_ms(n: int = 400) -> tuple[float, float]:
    """p50 of (served act) - p50 of (direct act), same zero-cost policy and CALVIN state-only obs."""
    from vla_bench.policy import Session
    from vla_bench.service import ServedPolicy, ServiceConfig, serve_forever
    from vla_bench.suite import EnvConfig
    from vla_bench.suites.calvin import CalvinSuite
    from vla_bench.testing import SyntheticModel

    suite = CalvinSuite(num_sequences=1)
    env = suite.make_env(EnvConfig(cameras=()))
    ep = suite.episodes("ABC_D")[0]
    obs = env.reset(ep)
    direct = SyntheticModel(base_ms=0, per_item_ms=0)
    s = Session.start(ep, env.action_spec)
    direct.reset(s)
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ServiceConfig(os.path.join(tmp, "p.sock"), os.urandom(16), max_batch=8, max_wait_ms=20)
        parent, child = ctx.Pipe()
        svc = ctx.Process(target=serve_forever, args=("vla_bench.testing:SyntheticModel",
                                                      {"base_ms": 0, "per_item_ms": 0}, cfg, child), daemon=True)
        svc.start()
        assert parent.recv()[0] == "ready"
        served = ServedPolicy(cfg.address, cfg.authkey)
        s2 = Session.start(ep, env.action_spec, "bench:")
        served.reset(s2)
        d, v = [], []
        for _ in range(n):  # interleaved, so both see the same machine load
            t = time.perf_counter()
            direct.act_batch([s], [obs])
            d.append(time.perf_counter() - t)
            t = time.perf_counter()
            served.act(s2, obs)
            v.append(time.perf_counter() - t)
        served.close()
        parent.send(None)
        svc.join(5)
    return 1000 * statistics.median(d), 1000 * statistics.median(v)


def backend_eps_per_s(backend: str, episodes: int, workers: int) -> float:
    """Episodes/s of one evaluate() call. For Ray the cluster is up before the clock starts (as with
    `ray start`); each run still starts its own env workers, as the local backend does."""
    from vla_bench.runner import EvalConfig, evaluate

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        evaluate(EvalConfig(suite="calvin", policy="calvin-expert", episodes=episodes, workers=workers,
                            backend=backend, results_dir=tmp, progress=False))
        return episodes / (time.perf_counter() - t0)


def udvla_batch_ratio(batch: int = 8, repeats: int = 3) -> tuple[float, float] | None:
    try:
        import torch

        from vla_bench import registry
        from vla_bench.policy import Session, as_policy
        from vla_bench.suite import EnvConfig
        from vla_bench.suites.calvin import CalvinSuite
    except ImportError:
        return None
    torch.set_num_threads(1)
    policy = as_policy(registry.make_policy("udvla", suite="calvin"), "udvla")
    suite = CalvinSuite(num_sequences=batch)
    env = suite.make_env(EnvConfig())
    sessions, obs = [], []
    for ep in suite.episodes("ABC_D")[:batch]:
        obs.append(env.reset(ep))
        s = Session.start(ep, env.action_spec)
        policy.reset(s)
        sessions.append(s)
    one, many = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        for s, o in zip(sessions, obs):
            policy.act_batch([s], [o])
        one.append(time.perf_counter() - t)
        t = time.perf_counter()
        policy.act_batch(sessions, obs)
        many.append(time.perf_counter() - t)
    return statistics.median(one), statistics.median(many)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--workers", type=int, default=8)
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--max-wait-ms", type=float, default=20.0)
    ap.add_argument("--skip-ray", action="store_true")
    ap.add_argument("--skip-udvla", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load average before: "
          f"{os.getloadavg()[0]:.2f}\n")
    rows = []
    batched, _ = served_calls_per_s(args.workers, args.seconds, args.workers, args.max_wait_ms)
    single, _ = served_calls_per_s(args.workers, args.seconds, 1, args.max_wait_ms)
    rows.append((f"policy calls/s, synthetic 50 ms + 2 ms/item, {args.workers} CALVIN state-only workers, "
                 f"max_wait {args.max_wait_ms:g} ms",
                 f"batched {batched:.1f} vs one at a time {single:.1f}", f"{batched / single:.2f}x (target >= 5x)"))
    d, v = added_latency_ms()
    rows.append(("p50 per request, zero-cost policy, 1 worker", f"served {v:.3f} ms vs direct {d:.3f} ms",
                 f"+{v - d:.3f} ms (target <= 1 ms)"))
    if not args.skip_ray:
        try:
            import ray

            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
            before = backend_eps_per_s("local", args.episodes, 2)  # local, Ray, local: the load may drift
            rayr = backend_eps_per_s("ray", args.episodes, 2)
            after = backend_eps_per_s("local", args.episodes, 2)
            ray.shutdown()
            local = (before + after) / 2
            rows.append((f"calvin-expert episodes/s, {args.episodes} sequences, 2 workers (Ray cluster already up)",
                         f"ray {rayr:.3f} vs local {before:.3f} / {after:.3f} (before / after)",
                         f"{rayr / local:.2f}x (target >= 0.95x)"))
        except ImportError:
            rows.append(("Ray backend", "ray not installed", "-"))
    if not args.skip_udvla:
        r = udvla_batch_ratio()
        if r:
            rows.append(("UD-VLA tiny JD3P, 8 observations, 1 thread", f"8 calls of 1: {r[0]:.2f} s vs one "
                         f"act_batch of 8: {r[1]:.2f} s", f"{r[0] / r[1]:.2f}x"))
    print("| measure | values | ratio |\n| --- | --- | --- |")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
