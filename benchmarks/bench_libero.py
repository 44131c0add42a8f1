"""LIBERO speed: steps/s with and without rendering, harness env vs the bare LIBERO loop, cost per option.

    VLA_BENCH_ASSETS=... python benchmarks/bench_libero.py [--steps 15] [--physics-steps 100]

Prints two markdown tables. The first: every row runs libero_spatial task 0, init state 0, one process, random
small actions; "reset" is seed + reset + set_init_state + the 10 wait steps; harness rows read every camera
image every ``read`` steps (frames are rendered when read: 1 = every frame, 10 = what a chunk-10 policy reads).
The second: the cost of one failed LIBERO-Goal episode (its 300 policy steps) run by a chunk-10
policy that reads its cameras (``vla_bench.testing:ImageChunks``), through the runner with lazy frames, through
the runner with every frame read, and in the official openpi-style loop (which renders every step).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from vla_bench.registry import make_suite
from vla_bench.suite import EnvConfig


def bare_loop(size: int, cameras: list[str], steps: int, rng) -> tuple[float, float, float]:
    from vla_bench.suites.libero import tasks as T
    from vla_bench.suites.libero.runtime import import_libero_envs

    envs, _ = import_libero_envs()
    t = time.perf_counter()
    kwargs = dict(bddl_file_name=str(T.task("libero_spatial", 0).bddl_file), camera_heights=size, camera_widths=size)
    env = envs.OffScreenRenderEnv(**kwargs, camera_names=cameras) if cameras else \
        envs.OffScreenRenderEnv(**kwargs, use_camera_obs=False)
    build = time.perf_counter() - t
    t = time.perf_counter()
    env.seed(7)
    env.reset()
    env.set_init_state(T.init_states("libero_spatial", 0)[0])
    for _ in range(10):
        env.step([0, 0, 0, 0, 0, 0, -1])
    reset = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-0.3, 0.3, 7))
    rate = steps / (time.perf_counter() - t)
    env.close()
    return build, reset, rate


def harness(options: dict, config: EnvConfig, steps: int, rng, read: int = 1) -> tuple[float, float, float, tuple]:
    suite = make_suite("libero", **options)
    spec = suite.episodes("libero_spatial")[0]
    t = time.perf_counter()
    env = suite.make_env(config)
    obs = env.reset(spec)  # builds the scene on first use
    first = time.perf_counter() - t
    t = time.perf_counter()
    obs = env.reset(spec)
    reset = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(steps):
        obs = env.step(rng.uniform(-0.3, 0.3, 7)).obs
        if i % read == 0:
            for name in obs.images:
                obs.images[name]
    rate = steps / (time.perf_counter() - t)
    env.close()
    return first - reset, reset, rate, suite.protocol("libero_spatial").deviations


def episode_cost(steps: int = 300) -> list[tuple[str, float]]:
    """s per failed LIBERO-Goal episode of ``steps`` policy steps, chunk-10 policy reading both cameras."""
    import tempfile

    from vla_bench.runner import EvalConfig, evaluate
    from vla_bench.suites.libero import protocol as P
    from vla_bench.suites.libero import tasks as T
    from vla_bench.suites.libero.runtime import import_libero_envs

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, observers in (("runner, lazy frames (1 read in 10)", ()),
                                ("runner, every frame read", (("vla_bench.testing:ReadEveryFrame", {}),))):
            cfg = EvalConfig(suite="libero", split="libero_goal", policy="vla_bench.testing:ImageChunks",
                             policy_options={"chunk": 10}, episodes=1, workers=0, results_dir=tmp, run_name=name[:10],
                             progress=False, observers=observers)
            t = time.perf_counter()
            evaluate(cfg)
            out.append((name, time.perf_counter() - t))
        envs, _ = import_libero_envs()
        t = time.perf_counter()
        env = envs.OffScreenRenderEnv(bddl_file_name=str(T.task("libero_goal", 0).bddl_file), camera_heights=256,
                                      camera_widths=256)
        env.seed(0)
        env.reset()
        raw = env.set_init_state(T.init_states("libero_goal", 0)[0])
        for _ in range(P.NUM_WAIT_STEPS):
            raw, _, _, _ = env.step(list(P.DUMMY_ACTION))
        chunk = []
        for i in range(steps):  # openpi's loop: a new chunk from the frame every 10 steps; every step renders
            if not chunk:
                cue = float(raw["agentview_image"].mean() - raw["robot0_eye_in_hand_image"].mean()) / 255.0
                chunk = [[0.1 * cue, 0.0, -0.1, 0.0, 0.0, 0.0, -1.0]] * 10
            raw, _, done, _ = env.step(chunk.pop(0))
            if done:
                break
        env.close()
        out.append(("official openpi-style loop (renders every step)", time.perf_counter() - t))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=15, help="policy steps per rendered row")
    ap.add_argument("--physics-steps", type=int, default=100, help="policy steps per physics-only row")
    ap.add_argument("--lazy-only", action="store_true", help="only the frames-read rows and the episode cost")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    both = ["agentview", "robot0_eye_in_hand"]
    rows = []

    def add(name, build, reset, rate, dev=()):
        rows.append((name, build, reset, rate, ", ".join(dev) or "official"))
        print(f"  {name}: {rate:.2f} steps/s", flush=True)

    add("bare LIBERO loop, 256 px, both cameras (renders every step)", *bare_loop(256, both, args.steps, rng))
    add("harness, 256 px, both cameras (official), every frame read", *harness({}, EnvConfig(), args.steps, rng))
    add("harness, 256 px, both cameras (official), 1 frame in 10 read",
        *harness({}, EnvConfig(), 10 * args.steps, rng, read=10))
    if not args.lazy_only:
        add("harness, 256 px, agentview only", *harness({}, EnvConfig(cameras=("agentview",)), args.steps, rng))
        add("harness, 256 px, wrist only", *harness({}, EnvConfig(cameras=("wrist",)), args.steps, rng))
        add("harness, 256 px rendered, resized to 224", *harness({}, EnvConfig(image_size=224), args.steps, rng))
        add("harness, rendered at 224 px, both", *harness({"image_size": 224}, EnvConfig(), args.steps, rng))
        add("harness, rendered at 128 px, both", *harness({"image_size": 128}, EnvConfig(), args.steps, rng))
        add("harness, soft reset (no model rebuild), both",
            *harness({"hard_reset": False}, EnvConfig(), args.steps, rng))
        add("bare LIBERO loop, no camera obs", *bare_loop(256, [], args.physics_steps, rng))
        add("harness, no cameras (no GL context)", *harness({}, EnvConfig(cameras=()), args.physics_steps, rng))
        add("harness, no cameras, privileged state", *harness({}, EnvConfig(cameras=(), privileged=True),
                                                               args.physics_steps, rng))
    gl = os.environ.get("MUJOCO_GL")
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"\n### LIBERO speed (MUJOCO_GL={gl}, {os.cpu_count()} CPUs, one process, load average {load})\n")
    print("| configuration | build s | reset s | steps/s | ms/step | protocol |")
    print("|---|---|---|---|---|---|")
    for name, build, reset, rate, dev in rows:
        print(f"| {name} | {build:.1f} | {reset:.1f} | {rate:.2f} | {1000 / rate:.0f} | {dev} |")
    every, lazy = rows[1][3], rows[2][3]
    print(f"\nLazy frames: reading 1 frame in 10 runs at {lazy / every:.1f}x the steps/s of reading every frame "
          "(both cameras, 256 px).")
    cost = episode_cost()
    print(f"\n### One failed LIBERO-Goal episode (300 policy steps, its official limit), chunk-10 policy reading both "
          "cameras, 256 px, one process\n")
    print("| loop | s/episode | vs runner with lazy frames |")
    print("|---|---|---|")
    for name, sec in cost:
        print(f"| {name} | {sec:.1f} | {sec / cost[0][1]:.1f}x |")


if __name__ == "__main__":
    main()
