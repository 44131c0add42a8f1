"""Fingerprints of the scripted LIBERO expert's rollouts: sha256 over each episode's action sequence, its step
count and success, on episodes that between them use every skill in ``suites/libero/motions.py``.

    VLA_BENCH_ASSETS=../shared/assets .venv/bin/python benchmarks/libero_expert_hashes.py --out /tmp/hashes.json
    .venv/bin/python benchmarks/libero_expert_hashes.py --compare /tmp/hashes_before.json   # exit 1 on a change

Physics only (no cameras, privileged state). Run it before and after a change to the expert that should not
change behaviour (a refactor): every hash must match. ``phases_sha256`` also covers the ``policy.phase``
strings (``benchmarks/libero_expert.py --trace``) step by step; ``phases_seen`` lists the skill:phase pairs
visited, and the run ends with the phases of ``motions.py`` no episode visited. ``--only split:task:init``
runs a subset.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time

import numpy as np

from vla_bench.registry import make_policy, make_suite
from vla_bench.suite import EnvConfig

# (split, task, init): between them every skill (PickPlace and its side-entry, flat side-entry (a pan), drag-out,
# topple and slipped-but-landed branches, LayIn, Nudge, Drag, PushObject, TurnKnob, PullHandle (level and
# hooked), PushHandle, PullDoor, PushDoor); ``skills_seen`` lists the skills (and PickPlace's sub-skills) each
# episode ran.
EPISODES = [("libero_90", t, 2 if t == 89 else 0) for t in (6, 23, 5, 89, 42, 32, 29, 86, 33, 87, 35)] + [
    ("libero_10", 3, 5), ("libero_goal", 5, 2), ("libero_spatial", 0, 0), ("libero_goal", 7, 0),
    ("libero_goal", 3, 0)]


def rollout(env, policy, spec) -> dict:
    obs = env.reset(spec)
    policy.reset(spec, env.action_spec)
    actions, phases = hashlib.sha256(), hashlib.sha256()
    skills, steps, res, seen, visited = None, 0, None, set(), set()
    for _ in range(spec.max_steps):
        a = env.action_spec.validate(policy.act(obs))[0]
        skills = skills or [type(s).__name__ for s in (policy.skills or [])]
        actions.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        phases.update(policy.phase.encode() + b"\n")
        names = [part.rstrip("0123456789") for part in policy.phase.split(":")]
        seen.update(names[:-1])
        visited.add(":".join(names))
        res = env.step(a)
        steps += 1
        obs = res.obs
        if res.done:
            break
    return {"actions_sha256": actions.hexdigest(), "phases_sha256": phases.hexdigest(), "steps": steps,
            "success": bool(res.success), "skills": skills,
            "skills_seen": sorted(seen), "phases_seen": sorted(visited)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None, help="write the JSON here (it is always printed)")
    ap.add_argument("--compare", default=None, help="a previous output: exit 1 unless every episode matches")
    ap.add_argument("--only", nargs="*", default=None, help="split:task:init, a subset of the episodes")
    args = ap.parse_args()
    episodes = EPISODES
    if args.only:
        episodes = [(s, int(t), int(k)) for s, t, k in (x.split(":") for x in args.only)]
    suite = make_suite("libero")
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    policy = make_policy("libero-expert")
    out = {}
    try:
        for split, task, k in episodes:
            spec = next(e for e in suite.episodes(split)
                        if e.init_state["task_id"] == task and e.init_state["init_state_index"] == k)
            t0 = time.time()
            rec = rollout(env, policy, spec)
            key = f"{split}:{task}:{k}"
            out[key] = rec
            print(f"{key}: {rec['steps']} steps, success={rec['success']}, {rec['skills']}, "
                  f"{rec['actions_sha256'][:16]} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    finally:
        env.close()
    from vla_bench.suites.libero import motions as M

    visited = {ph for rec in out.values() for ph in rec["phases_seen"]}
    never = [f"{cls.name}:{ph}" for cls in (M.PickPlace, M.PullHandle, M.PushHandle, M.TurnKnob, M.PushDoor,
                                             M.PullDoor, M.PushObject, M.Nudge, M.Drag, M.LayIn)
             for ph in cls.Phase if ph not in ("start", "done") and not any(v.endswith(f"{cls.name}:{ph}") for v in visited)]
    print(f"phases no episode visited: {never}", file=sys.stderr)
    text = json.dumps(out, indent=1, sort_keys=True)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    if args.compare:
        with open(args.compare) as f:
            ref = json.load(f)
        bad = [k for k in out if k not in ref or {f: ref[k][f] for f in ("actions_sha256", "steps", "success")}
               != {f: out[k][f] for f in ("actions_sha256", "steps", "success")}]
        print(f"{len(out) - len(bad)}/{len(out)} episodes identical to {args.compare}"
              + (f"; differ: {bad}" if bad else ""), file=sys.stderr)
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
