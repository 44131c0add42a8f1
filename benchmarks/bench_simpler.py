"""SimplerEnv speed: steps/s with and without rendering, the harness env against the bare ManiSkill loop.

    VLA_BENCH_ASSETS=../shared/assets python benchmarks/bench_simpler.py [--tasks carrot,eggplant|all] [--steps 60]

Random small actions (+-1 cm, +-0.05 rad, random gripper), one CPU env, prints a markdown table. Frames are
rendered when read: the harness rows read the camera every step, or one step in 10 (a chunk-10 policy); the bare
ManiSkill loop renders every step.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from vla_bench.registry import make_suite
from vla_bench.suite import EnvConfig


def _actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, size=(n, 7)) * np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 1.0])
    return a.astype(np.float32)


def bench_harness(suite, spec, render: bool, steps: int, read: int = 1) -> dict:
    """``read``: the camera image is read every ``read`` steps (frames are rendered when read)."""
    t0 = time.perf_counter()
    env = suite.make_env(EnvConfig(cameras=None if render else ()))
    env.sim(spec.task)
    create = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.reset(spec)
    reset = time.perf_counter() - t0
    for a in _actions(5):  # warm-up: lavapipe compiles its shaders on the first frames
        for img in env.step(a).obs.images.values():
            pass
    env.reset(spec)
    t0 = time.perf_counter()
    for i, a in enumerate(_actions(steps)):
        res = env.step(a)
        if i % read == 0:
            for name in res.obs.images:
                res.obs.images[name]
        if res.done:
            env.reset(spec)
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return {"create_s": create, "reset_s": reset, "steps_per_s": rate}


def bench_bare(spec, render: bool, steps: int) -> dict:
    """ManiSkill as SimplerEnv's own script drives it (gym.make); physics-only via the class-attribute trick."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.envs.tasks.digital_twins.bridge_dataset_eval.base_env import BaseBridgeEnv

    from vla_bench.suites.simpler.env import default_render_backend

    saved = (BaseBridgeEnv.SUPPORTED_OBS_MODES, BaseBridgeEnv.rgb_overlay_mode)
    if render:
        kw = dict(obs_mode="rgb+segmentation", render_backend=default_render_backend(),
                  sensor_configs={"shader_pack": "default"})
    else:
        BaseBridgeEnv.SUPPORTED_OBS_MODES = ["rgb+segmentation", "state_dict", "none"]
        BaseBridgeEnv.rgb_overlay_mode = "none"
        kw = dict(obs_mode="state_dict", render_backend="none")
    try:
        t0 = time.perf_counter()
        env = gym.make(spec.task, num_envs=1, **kw)
        create = time.perf_counter() - t0
        t0 = time.perf_counter()
        env.reset(seed=spec.seed, options={"episode_id": spec.init_state["episode_id"]})
        reset = time.perf_counter() - t0
        for a in _actions(5):  # the same warm-up as the harness rows
            env.step(a[None])
        env.reset(seed=spec.seed, options={"episode_id": spec.init_state["episode_id"]})
        t0 = time.perf_counter()
        for a in _actions(steps):
            _, _, _, truncated, _ = env.step(a[None])
            if bool(truncated[0]):
                env.reset(seed=spec.seed, options={"episode_id": spec.init_state["episode_id"]})
        rate = steps / (time.perf_counter() - t0)
        env.close()
    finally:
        BaseBridgeEnv.SUPPORTED_OBS_MODES, BaseBridgeEnv.rgb_overlay_mode = saved
    return {"create_s": create, "reset_s": reset, "steps_per_s": rate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="carrot", help="comma-separated substrings of task ids, or 'all'")
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    suite = make_suite("simpler")
    tasks = suite.tasks() if args.tasks == "all" else [
        t for t in suite.tasks() if any(k.lower() in t.lower() for k in args.tasks.split(","))]
    rows = []
    for task in tasks:
        spec = next(e for e in suite.episodes() if e.task == task)
        for render in (True, False):
            # harness first: it sets MS_ASSET_DIR before mani_skill is imported
            h = bench_harness(suite, spec, render, args.steps)
            b = bench_bare(spec, render, args.steps)
            rows.append((task, "RGB 640x480 + overlay, every frame read" if render else "physics only", h, b))
            if render:
                lazy = bench_harness(suite, spec, True, args.steps, read=10)
                rows.append((task, "RGB 640x480 + overlay, 1 frame in 10 read", lazy, b))
    from vla_bench.suites.simpler.env import default_render_backend

    print(f"\nSimplerEnv speed, one env, {args.steps} random steps; {platform.machine()}, {os.cpu_count()} cores, "
          f"render_backend={default_render_backend()!r}, load average "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())} (first RGB create includes renderer start-up)\n")
    print("| task | mode | harness steps/s | bare ManiSkill steps/s | harness/bare | create s (h / bare) "
          "| reset s (h / bare) |")
    print("|---|---|---|---|---|---|---|")
    for task, mode, h, b in rows:
        print(f"| {task} | {mode} | {h['steps_per_s']:.1f} | {b['steps_per_s']:.1f} | "
              f"{h['steps_per_s'] / b['steps_per_s']:.2f} | {h['create_s']:.2f} / {b['create_s']:.2f} | "
              f"{h['reset_s']:.2f} / {b['reset_s']:.2f} |")


if __name__ == "__main__":
    main()
