"""CALVIN episode reset cost: a fresh PyBullet world per episode (fresh_physics=True) vs the carried-over one.

    VLA_BENCH_ASSETS=../shared/assets python benchmarks/bench_calvin_reset.py [--resets 30] [--sequences 10]

Reset cost: ``CalvinSim.reset`` after 5 steps (so a fresh-physics reset rebuilds), state-only and with both
TinyRenderer cameras (the reset renders them). Episode cost: state-only calvin-expert sequences (reset +
rollout + policy), the two modes interleaved sequence by sequence in one process. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def reset_ms(episodes, cameras, fresh: bool, n: int) -> float:
    from vla_bench.suites.calvin.sim import CalvinSim

    sim = CalvinSim("D", cameras=cameras, fresh_physics=fresh)
    act = np.array([0.3, 0, -0.3, 0, 0, 0, -1.0])
    times = []
    try:
        for k in range(n + 1):
            ep = episodes[k % len(episodes)]
            t = time.perf_counter()
            sim.reset(ep.init_state["robot_obs"], ep.init_state["scene_obs"])
            times.append(time.perf_counter() - t)
            for _ in range(5):
                sim.step(act, render=False)
    finally:
        sim.close()
    return float(np.median(times[1:]) * 1e3)  # the first reset after construction never rebuilds


def expert_sequence(env, spec) -> tuple[float, int]:
    from vla_bench.suites.calvin.expert import CalvinExpertPolicy

    policy = CalvinExpertPolicy()
    t = time.perf_counter()
    obs = env.reset(spec)
    policy.reset(spec, env.action_spec)
    steps = 0
    while True:
        res = env.step(env.action_spec.validate(policy.act(obs))[0])
        obs, steps = res.obs, steps + 1
        if res.done:
            break
        if res.subtask_changed:
            policy.reset(spec, env.action_spec)
    return time.perf_counter() - t, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resets", type=int, default=30)
    ap.add_argument("--sequences", type=int, default=10, help="calvin-expert sequences per mode (0: skip)")
    args = ap.parse_args()

    from vla_bench.registry import make_suite
    from vla_bench.suite import EnvConfig

    suite = make_suite("calvin")
    episodes = suite.episodes("ABC_D")
    load0 = os.getloadavg()
    rows = []
    for label, cams in (("state-only", ()), ("both cameras", ("static", "gripper"))):
        old = reset_ms(episodes[:10], cams, False, args.resets)
        new = reset_ms(episodes[:10], cams, True, args.resets)
        rows.append((f"reset, {label}: carried-over world / fresh world (median)",
                     f"{old:.1f} ms / {new:.1f} ms (+{new - old:.1f} ms)"))
    if args.sequences:
        envs = {f: suite.make_env(EnvConfig(cameras=(), privileged=True)) for f in (False, True)}
        for f, env in envs.items():
            env.sim.fresh_physics = f
        tot = {f: [0.0, 0] for f in envs}
        for spec in [episodes[0], *episodes[:args.sequences]]:  # the first is a warm-up
            for f, env in envs.items():
                dt, n = expert_sequence(env, spec)
                if spec is not episodes[0] or tot[f][1]:
                    tot[f][0] += dt
                    tot[f][1] += n
        for env in envs.values():
            env.close()
        per = {f: tot[f][0] / args.sequences * 1e3 for f in envs}
        rows.append((f"calvin-expert sequence, state-only, carried-over / fresh ({args.sequences} sequences)",
                     f"{per[False]:.0f} ms / {per[True]:.0f} ms ({100 * (per[True] / per[False] - 1):+.1f}%)"))
        rows.append(("steps per sequence, carried-over / fresh (results differ: carry-over changes them)",
                     f"{tot[False][1] / args.sequences:.0f} / {tot[True][1] / args.sequences:.0f}"))
    load1 = os.getloadavg()
    print(f"CALVIN reset benchmark — {os.cpu_count()} cores, load average {load0[0]:.2f} -> {load1[0]:.2f}\n")
    print("| measurement | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
