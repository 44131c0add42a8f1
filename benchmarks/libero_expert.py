"""Success of the scripted LIBERO expert per task (physics only, no rendering); markdown table.

    python benchmarks/libero_expert.py --split libero_goal --inits 3 [--tasks 0 3] [--trace]

Any split (libero_spatial, libero_object, libero_goal, libero_10, libero_90). ``--trace`` prints, per
episode, the skill phases the expert went through with the step each began (``pull1:approach`` = skill 1 of
the plan, a PullHandle, in its approach phase), to see where a failed episode lost its time. The figures in
BENCHMARKS.md come from ``vla-bench eval ... --policy libero-expert --episodes-per-task N --workers 1``
and from this script (same episodes, same physics; the harness adds crash isolation and the report).
``--json`` writes per-episode records.
"""
from __future__ import annotations

import argparse
import json
import time

from vla_bench.registry import make_policy, make_suite
from vla_bench.suite import EnvConfig


def run_episode(env, policy, spec, trace=False):
    obs = env.reset(spec)
    policy.reset(spec, env.action_spec)
    phases = []
    while True:
        chunk = env.action_spec.validate(policy.act(obs))
        if trace and (not phases or phases[-1][0] != policy.phase):
            phases.append((policy.phase, obs.step))
        for a in chunk:
            res = env.step(a)
            obs = res.obs
            if res.done:
                break
        if res.done:
            return res.success, obs.step, phases


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--split", default="libero_spatial")
    ap.add_argument("--inits", type=int, default=10, help="first N init states of each task")
    ap.add_argument("--tasks", type=int, nargs="*", default=None)
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--json", default=None, help="also write per-episode results here")
    args = ap.parse_args()
    suite = make_suite("libero")
    policy = make_policy("libero-expert", on_unsupported="hold")
    env = suite.make_env(EnvConfig(cameras=(), privileged=True))
    names = suite.tasks(args.split)
    tasks = args.tasks if args.tasks is not None else range(len(names))
    by_id = {(e.init_state["task_id"], e.init_state["init_state_index"]): e for e in suite.episodes(args.split)}
    rows, records = [], []
    t0 = time.time()
    for t in tasks:
        wins, steps = 0, []
        for k in range(args.inits):
            spec = by_id[(t, k)]
            ok, n, phases = run_episode(env, policy, spec, trace=args.trace)
            wins += ok
            steps.append(n)
            records.append({"task_id": t, "init": k, "success": ok, "steps": n})
            if args.trace:
                print(f"t{t:02d} e{k:02d} {'OK  ' if ok else 'FAIL'} {n:3d} {phases}", flush=True)
        rows.append((t, names[t], wins, args.inits, sum(steps) / len(steps)))
        print(f"task {t}: {wins}/{args.inits}", flush=True)
    env.close()
    total = sum(r[2] for r in rows)
    n = sum(r[3] for r in rows)
    print(f"\n### libero-expert on {args.split} (first {args.inits} init states, {time.time() - t0:.0f} s)\n")
    print("| id | task | success | mean steps |\n|---|---|---|---|")
    for t, name, w, k, s in rows:
        print(f"| {t} | {name} | {w}/{k} ({100 * w / k:.0f}%) | {s:.0f} |")
    print(f"| | **total** | **{total}/{n} ({100 * total / max(n, 1):.1f}%)** | |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f)


if __name__ == "__main__":
    main()
