"""Runner overhead against a bare loop over the same env, and the 1 -> 2 worker speed-up.

    .venv/bin/python benchmarks/bench_runner.py [--suite calvin] [--episodes 16]

Uses the random policy state-only (no cameras), so the measurement is the harness, not the renderer.
Prints a markdown table; both numbers are ratios measured in one run.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

from vla_bench import registry
from vla_bench.episode import Job, run_episode
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.suite import EnvConfig


def bare_loop(suite, env, policy, episodes):
    steps = 0
    t0 = time.perf_counter()
    for spec in episodes:
        obs = env.reset(spec)
        policy.reset(spec, env.action_spec)
        while True:
            res = env.step(policy.act(obs)[0])
            obs = res.obs
            steps += 1
            if res.done:
                break
            if res.subtask_changed:
                policy.reset(spec, env.action_spec)
    return steps, time.perf_counter() - t0


def harness_loop(env, policy, episodes, job):
    steps = 0
    t0 = time.perf_counter()
    for spec in episodes:
        steps += run_episode(env, policy, spec, job).steps
    return steps, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="calvin")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    suite = registry.make_suite(args.suite)
    split = suite.default_split
    episodes = suite.episodes(split)[: args.episodes]
    env = suite.make_env(EnvConfig(cameras=()))
    policy = registry.make_policy("random")
    job = Job(suite=args.suite, suite_options={}, policy="random", policy_options={},
              reset_policy_each_subtask=bool(suite.protocol(split).constants.get("reset_policy_each_subtask")))
    bare, harn = [], []
    for _ in range(args.repeats):  # interleaved so drift in machine load hits both alike
        s1, t1 = bare_loop(suite, env, policy, episodes[:4])
        s2, t2 = harness_loop(env, policy, episodes[:4], job)
        bare.append(t1 / s1)
        harn.append(t2 / s2)
    b, h = min(bare), min(harn)
    env.close()

    def timed(workers):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            evaluate(EvalConfig(suite=args.suite, policy="random", episodes=args.episodes, workers=workers,
                                results_dir=tmp, run_name="w", progress=False))
            return time.perf_counter() - t0

    w1, w2 = timed(1), timed(2)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; suite {args.suite}, state-only, random policy\n")
    print("| measurement | value |\n| --- | --- |")
    print(f"| bare loop, ms/step | {1000 * b:.3f} |")
    print(f"| harness loop (run_episode), ms/step | {1000 * h:.3f} |")
    print(f"| runner overhead per step | {100 * (h / b - 1):+.1f}% |")
    print(f"| {args.episodes} episodes, 1 worker process (incl. start-up), s | {w1:.1f} |")
    print(f"| {args.episodes} episodes, 2 worker processes (incl. start-up), s | {w2:.1f} |")
    print(f"| 1 -> 2 workers speed-up | {w1 / w2:.2f}x |")


if __name__ == "__main__":
    main()
