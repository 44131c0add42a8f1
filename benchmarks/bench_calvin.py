"""CALVIN env speed: steps/s with both cameras and state-only, seconds per sequence (random policy).

    VLA_BENCH_ASSETS=../shared/assets python benchmarks/bench_calvin.py [--steps 300] [--sequences 3]

Prints a markdown table with the machine. Reference (official calvin_env on a 2-vCPU Xeon, spec §7.2):
about 16 steps/s with both TinyRenderer cameras, about 930 steps/s state-only.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import pybullet  # noqa: F401  (version printed below)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{cpu}, {os.cpu_count()} cores, load {load:.2f}, Python {platform.python_version()}, "
            f"numpy {np.__version__}, pybullet 3.2.7 ({platform.system()} {platform.machine()})")


def _read(obs) -> None:
    for img in obs.images.values():  # frames are rendered when read (vla_bench.types.LazyImages)
        img.shape


def steps_per_s(env, episode, n: int, rng, read_every: int = 1) -> float:
    """Steps/s reading the camera frame every ``read_every`` steps (a policy with chunks of k reads 1 in k)."""
    env.reset(episode)
    t = time.perf_counter()
    for i in range(n):
        res = env.step(rng.uniform(-1, 1, 7))
        if i % read_every == read_every - 1:
            _read(res.obs)
        if res.done:
            env.reset(episode)
    return n / (time.perf_counter() - t)


def seconds_per_sequence(env, episodes, rng) -> tuple[float, float]:
    """Mean wall seconds and mean env steps per random-policy sequence."""
    times, steps = [], []
    for ep in episodes:
        t = time.perf_counter()
        env.reset(ep)
        n = 0
        while True:
            n += 1
            res = env.step(rng.uniform(-1, 1, 7))
            _read(res.obs)
            if res.done:
                break
        times.append(time.perf_counter() - t)
        steps.append(n)
    return float(np.mean(times)), float(np.mean(steps))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="steps for the state-only rate (cameras: steps/5)")
    ap.add_argument("--sequences", type=int, default=3, help="state-only random-policy sequences")
    ap.add_argument("--camera-sequences", type=int, default=1, help="random-policy sequences with cameras (0: skip)")
    ap.add_argument("--renderer", default="tiny", choices=("tiny", "egl"))
    args = ap.parse_args()

    from vla_bench.registry import make_suite
    from vla_bench.suite import EnvConfig

    suite = make_suite("calvin", renderer=args.renderer)
    t = time.perf_counter()
    episodes = suite.episodes("ABC_D")
    t_list = time.perf_counter() - t
    rng = np.random.default_rng(0)
    rows = [("list 1000 episodes (sequences cached)", f"{t_list:.2f} s")]

    t = time.perf_counter()
    state = suite.make_env(EnvConfig(cameras=()))
    rows.append(("env construction, state-only", f"{time.perf_counter() - t:.2f} s"))
    t = time.perf_counter()
    for ep in episodes[:20]:
        state.reset(ep)
    rows.append(("reset from (robot_obs, scene_obs), state-only", f"{(time.perf_counter() - t) / 20 * 1e3:.2f} ms"))
    rate = steps_per_s(state, episodes[0], args.steps, rng)
    rows.append(("env steps/s, state-only (physics + IK + obs + info + oracle)", f"{rate:.0f}"))
    sec, n = seconds_per_sequence(state, episodes[:args.sequences], rng)
    rows.append((f"s per sequence, random policy, state-only ({n:.0f} steps avg)", f"{sec:.2f} s"))
    state.close()

    cams = suite.make_env(EnvConfig())
    for cam in ("static", "gripper"):
        t = time.perf_counter()
        for _ in range(10):
            cams.sim.render(cam)
        rows.append((f"render {cam} ({args.renderer})", f"{(time.perf_counter() - t) / 10 * 1e3:.1f} ms"))
    rate = steps_per_s(cams, episodes[0], max(10, args.steps // 5), rng)
    rows.append((f"env steps/s, both cameras read every step ({args.renderer})", f"{rate:.1f}"))
    rate = steps_per_s(cams, episodes[0], max(50, args.steps // 2), rng, read_every=10)
    rows.append((f"env steps/s, both cameras read 1 step in 10 (chunks of 10; {args.renderer})", f"{rate:.1f}"))
    if args.camera_sequences:
        sec, n = seconds_per_sequence(cams, episodes[:args.camera_sequences], rng)
        rows.append((f"s per sequence, random policy, both cameras ({n:.0f} steps avg)", f"{sec:.1f} s"))
    cams.close()

    print(f"CALVIN env benchmark — {machine()}\n")
    print("| measurement | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
