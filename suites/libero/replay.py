"""Replaying the RNG of the published LIBERO loop, so that episode k gets the official trial k's layout.

The published loops (UD-VLA's evaluate_libero_emu.py, OpenVLA's run_libero_eval.py, openpi's
examples/libero/main.py) build one env per task, call ``env.seed(s)`` (= ``numpy.random.seed(s)``) once,
then for trial k call ``reset()`` and ``set_init_state(init_states[k])``. ``reset()`` draws from NumPy's
global RNG, and two things it sets survive ``set_init_state``:

* the fixture bodies (cabinet, stove, rack...: no free joint) are placed by writing ``model.body_pos`` /
  ``body_quat``; the init state holds qpos/qvel only;
* every hard reset re-runs ``_load_model``, which *appends* the task's open/close/turn-on samplers to
  ``object_property_initializers`` without clearing it, so reset k draws their values k + 2 times (the
  constructor loaded the model once). That changes how much RNG reset k consumes.

So trial k is fixed by two numbers per trial: the RNG state before reset k, and how many copies of the
property samplers the env holds then ("loads"). A :class:`ResetPlan` lists both for k = 0..n (entry n is the
state after the last reset). It is computed once per (task, seed) and cached on disk.

Computing it does not need k full resets: a hard reset's RNG use is exactly ``_reset_internal`` run on a
freshly compiled model, so we compile the model once, and per reset restore the pristine body poses,
``sim.reset()``, add one copy of the property samplers and call ``_reset_internal`` (about 20 ms instead of
about 400 ms). ``method="official"`` runs the published sequence itself (seed once, real resets) and is the
fallback when the env's own check (after reset k the RNG must be in plan state k + 1) ever fails.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vla_bench.suites.libero import protocol as P
from vla_bench.types import VlaBenchError

_MEMO: dict[tuple, "ResetPlan"] = {}


@dataclass(frozen=True)
class ResetPlan:
    """RNG state and property-sampler copies before reset k, k = 0..n (n + 1 entries)."""

    keys: np.ndarray  # (n + 1, 624) uint32: MT19937 key
    pos: np.ndarray  # (n + 1,) int
    has_gauss: np.ndarray  # (n + 1,) int
    gauss: np.ndarray  # (n + 1,) float: cached second Box-Muller value (randn uses it)
    loads: np.ndarray  # (n + 1,) int: model loads so far = copies of the property samplers held
    method: str = "fast"

    @property
    def n(self) -> int:
        return len(self.loads) - 1

    def state(self, k: int) -> tuple:
        return ("MT19937", self.keys[k].copy(), int(self.pos[k]), int(self.has_gauss[k]), float(self.gauss[k]))

    def matches(self, k: int, rng_state: tuple) -> bool:
        name, key, pos, has_gauss, gauss = rng_state
        return (
            name == "MT19937" and np.array_equal(key, self.keys[k]) and pos == self.pos[k]
            and has_gauss == self.has_gauss[k] and (not has_gauss or gauss == self.gauss[k])
        )

    @classmethod
    def from_states(cls, states: list[tuple], loads: list[int], method: str) -> "ResetPlan":
        return cls(
            keys=np.stack([np.asarray(s[1], dtype=np.uint32) for s in states]),
            pos=np.array([s[2] for s in states], dtype=np.int64),
            has_gauss=np.array([s[3] for s in states], dtype=np.int64),
            gauss=np.array([s[4] for s in states], dtype=np.float64),
            loads=np.array(loads, dtype=np.int64),
            method=method,
        )


@contextlib.contextmanager
def _keep_global_rng():
    saved = np.random.get_state()
    try:
        yield
    finally:
        np.random.set_state(saved)


def cache_root() -> Path:
    if os.environ.get("VLA_BENCH_LIBERO_RNG_CACHE"):
        return Path(os.environ["VLA_BENCH_LIBERO_RNG_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vla-bench" / "libero-rng"


def _scratch_env(bddl_file: str, hard_reset: bool):
    """Physics only (no camera, no GL): cameras and rendering draw nothing from the RNG."""
    from vla_bench.suites.libero.runtime import import_libero_envs

    import_libero_envs()
    from libero.libero.envs.env_wrapper import ControlEnv

    return ControlEnv(
        bddl_file_name=bddl_file, camera_names=["agentview"], use_camera_obs=False,
        has_offscreen_renderer=False, control_freq=P.CONTROL_HZ, controller=P.CONTROLLER,
        hard_reset=hard_reset,
    )


def compute_plan(bddl_file: str, seed: int, n: int, hard_reset: bool = True, method: str = "fast") -> ResetPlan:
    """The plan of the published loop for trials 0..n-1; leaves the global RNG as it found it."""
    from robosuite.utils.errors import RandomizationError

    with _keep_global_rng():
        env = _scratch_env(bddl_file, hard_reset)
        try:
            inner = env.env
            base = list(inner.object_property_initializers)  # one copy: the constructor's model load
            per_load = len(base)
            states, loads = [], []

            def record(n_loads):
                states.append(np.random.get_state())
                loads.append(n_loads)

            if method == "official":
                env.seed(seed)
                for _ in range(n):
                    record(len(inner.object_property_initializers) // per_load if per_load else 0)
                    env.reset()
                record(len(inner.object_property_initializers) // per_load if per_load else 0)
            elif method == "fast":
                if hard_reset:  # a model as a hard reset compiles it, before _reset_internal moves fixtures
                    inner._destroy_sim()
                    inner._load_model()
                    inner._initialize_sim()
                body_pos = inner.sim.model.body_pos.copy()
                body_quat = inner.sim.model.body_quat.copy()
                n_loads = 1
                env.seed(seed)
                for _ in range(n):
                    record(n_loads if per_load else 0)
                    while True:  # ControlEnv.reset retries on RandomizationError; each try is a new load
                        if hard_reset:
                            n_loads += 1
                            inner.sim.model.body_pos[:] = body_pos
                            inner.sim.model.body_quat[:] = body_quat
                        inner.object_property_initializers = base * n_loads
                        inner.sim.reset()
                        try:
                            inner._reset_internal()
                            break
                        except RandomizationError:
                            continue
                record(n_loads if per_load else 0)
            else:
                raise ValueError(f"unknown replay method {method!r}")
        finally:
            env.close()
    return ResetPlan.from_states(states, loads, method)


def _cache_path(split: str, task_id: int, seed: int, hard_reset: bool, n: int, bddl_sha: str) -> Path:
    key = {"format": P.REPLAY_FORMAT, "split": split, "task_id": task_id, "bddl_sha256": bddl_sha, "seed": seed,
           "hard_reset": hard_reset, "n": n, "versions": P.package_versions()}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    mode = "hard" if hard_reset else "soft"
    return cache_root() / f"{split}_t{task_id:02d}_seed{seed}_{mode}_n{n}_{digest}.npz"


def _load(path: Path, n: int) -> ResetPlan | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            plan = ResetPlan(keys=z["keys"], pos=z["pos"], has_gauss=z["has_gauss"], gauss=z["gauss"],
                             loads=z["loads"], method=str(z["method"]))
    except (OSError, KeyError, ValueError):
        return None
    return plan if plan.keys.shape == (n + 1, 624) and len(plan.loads) == n + 1 else None


def _save(path: Path, plan: ResetPlan) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    from vla_bench.fileio import atomic_write

    atomic_write(path, lambda f: np.savez(f, keys=plan.keys, pos=plan.pos, has_gauss=plan.has_gauss,  # concurrent
                                          gauss=plan.gauss, loads=plan.loads, method=np.array(plan.method)))  # workers: same bytes


def plan_for(split: str, task_id: int, seed: int, hard_reset: bool = True, *, method: str = "fast",
             refresh: bool = False) -> ResetPlan:
    """The task's plan: from this process's memo, else the disk cache, else computed (and cached)."""
    from vla_bench.suites.libero import tasks as T

    info = T.task(split, task_id)
    n = len(T.init_states(split, task_id))
    memo_key = (split, task_id, seed, hard_reset)
    if not refresh and memo_key in _MEMO:
        return _MEMO[memo_key]
    bddl_sha = hashlib.sha256(info.bddl_file.read_bytes()).hexdigest()
    path = _cache_path(split, task_id, seed, hard_reset, n, bddl_sha)
    plan = None if refresh else _load(path, n)
    if plan is None:
        plan = compute_plan(str(info.bddl_file), seed, n, hard_reset, method=method)
        with contextlib.suppress(OSError, VlaBenchError):  # a read-only cache only costs the recomputation
            _save(path, plan)
    _MEMO[memo_key] = plan
    return plan


def _bench(split: str, task_id: int, seed: int, k: int) -> dict[str, Any]:
    """Cost of preparing trial k: the official way (k resets), first-time replay, cached replay."""
    from vla_bench.suites.libero import tasks as T

    bddl = str(T.task(split, task_id).bddl_file)
    out: dict[str, Any] = {}
    t = time.perf_counter()
    with _keep_global_rng():
        env = _scratch_env(bddl, True)
        out["scratch_env_build_s"] = time.perf_counter() - t
        t = time.perf_counter()
        env.seed(seed)
        for _ in range(k):
            env.reset()
        out[f"official_{k}_resets_s"] = time.perf_counter() - t
        env.close()
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("VLA_BENCH_LIBERO_RNG_CACHE")
        os.environ["VLA_BENCH_LIBERO_RNG_CACHE"] = tmp
        try:
            _MEMO.clear()
            t = time.perf_counter()
            plan_for(split, task_id, seed)
            out["replay_first_time_s (build + 50 replayed resets + write)"] = time.perf_counter() - t
            _MEMO.clear()
            t = time.perf_counter()
            plan_for(split, task_id, seed)
            out["replay_cached_s (read)"] = time.perf_counter() - t
        finally:
            if old is None:
                os.environ.pop("VLA_BENCH_LIBERO_RNG_CACHE", None)
            else:
                os.environ["VLA_BENCH_LIBERO_RNG_CACHE"] = old
    return out


if __name__ == "__main__":  # python -m vla_bench.suites.libero.replay [split] [task_id] [seed] [k]
    import sys

    args = sys.argv[1:]
    res = _bench(args[0] if args else "libero_spatial", int(args[1]) if len(args) > 1 else 0,
                 int(args[2]) if len(args) > 2 else 0, int(args[3]) if len(args) > 3 else 49)
    for name, val in res.items():
        print(f"{name}: {val:.3f}")
