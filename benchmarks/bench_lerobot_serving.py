"""Batched serving of a LeRobot policy from its own venv (#28): episodes/s of `vla-bench eval --policy lerobot
--policy-python .venv-lerobot/bin/python --policy-workers 1 --workers 2` (the service batches the requests of both
env workers, --max-batch 8) against the same command with --max-batch 1 (the service runs one call at a time),
on the same checkpoint and the same held-out CALVIN episodes, in one run.

The checkpoint: a tiny ACT trained by `lerobot-train` for a few steps on a small `vla-bench record` CALVIN
recording (made first, in --work). It is not meant to solve anything: its episodes run to CALVIN's step limit,
so both arms step the simulator alike. `--n-action-steps 1` (the default) makes every step a policy call (ACT
closed loop, as with temporal ensembling), where serving matters most; a larger value executes that many actions
of each chunk open loop and calls the policy that much less.

    python benchmarks/bench_lerobot_serving.py [--work DIR] [--record-per-task 2] [--eval-per-task 2]
        [--train-steps 20] [--image-size 32] [--n-action-steps 1] [--rounds 1]
        [--checkpoint PATH --eval-start 10]   # a trained checkpoint instead (e.g. make lerobot-demo-calvin's)

``--checkpoint`` serves a LeRobot ``pretrained_model`` trained on CALVIN (the cameras and state of a `vla-bench
record` CALVIN recording), e.g. the full-size ACT of `make lerobot-demo-calvin`, on the sequences from
``--eval-start`` of each task (10: the ones its recording, 0..9, does not hold); nothing is recorded or trained.

Run under .venv (CALVIN, `vla-bench eval`); needs .venv-lerobot (`make install-lerobot`). Prints a markdown table:
per arm, the episodes, policy calls and wall of the eval command (including the start of the policy service, the
same in both arms) and episodes/s over the episodes' own time (sum of their wall times / env workers).
Arms alternate within each round so drift on a shared machine hits them alike.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LR_VENV = REPO / ".venv-lerobot"
TASKS = ("open_drawer", "move_slider_left")
SUITE = ["--suite", "calvin", "--split", "D_D", "--suite-arg", "chain_length=1"]


def _env(work: Path) -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(work / "hf-lerobot"), "WANDB_MODE": "disabled",
            "TOKENIZERS_PARALLELISM": "false", "PYTHONWARNINGS": "ignore"}


def _run(cmd: list[str], work: Path, **env: str) -> float:
    t0 = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True, env={**_env(work), **env}, cwd=REPO)
    if res.returncode != 0:
        raise SystemExit(f"failed ({res.returncode}): {' '.join(cmd)}\n{res.stdout[-3000:]}\n{res.stderr[-5000:]}")
    return time.monotonic() - t0


def _tasks() -> list[str]:
    return [x for t in TASKS for x in ("--task", t)]


def prepare(args, work: Path) -> Path:
    data, ckpt = work / "calvin-rec", work / "train-act"
    if not (data / "meta" / "info.json").exists():
        wall = _run([sys.executable, "-m", "vla_bench.cli", "record", *SUITE, *_tasks(), "--episode-range-per-task",
                     f"0:{args.record_per_task}", "--image-size", str(args.image_size), "--out", str(data),
                     "--workers", "1", "--no-progress"], work)
        print(f"recorded {data} in {wall:.0f} s", file=sys.stderr)
    if not (ckpt / "checkpoints" / "last").exists():
        shutil.rmtree(ckpt, ignore_errors=True)
        wall = _run([str(LR_VENV / "bin" / "lerobot-train"), "--dataset.repo_id=local/calvin-rec",
                     f"--dataset.root={data}", "--dataset.video_backend=pyav", "--policy.type=act",
                     "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.pretrained_backbone_weights=null",
                     "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
                     "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.latent_dim=8",
                     "--policy.chunk_size=10", "--policy.n_action_steps=10", f"--steps={args.train_steps}",
                     "--batch_size=4", "--num_workers=0", f"--save_freq={args.train_steps}", "--eval_freq=0",
                     "--wandb.enable=false", f"--output_dir={ckpt}"], work)
        print(f"trained {ckpt} ({args.train_steps} steps) in {wall:.0f} s", file=sys.stderr)
    return ckpt


def evaluate(args, work: Path, ckpt: Path, name: str, max_batch: int) -> dict:
    out = work / "runs" / name
    shutil.rmtree(out, ignore_errors=True)
    start = args.record_per_task if args.eval_start is None else args.eval_start
    wall = _run([sys.executable, "-m", "vla_bench.cli", "eval", *SUITE, *_tasks(), "--episode-range-per-task",
                 f"{start}:{start + args.eval_per_task}", "--policy", "lerobot", "--policy-arg", f"path={ckpt}",
                 "--policy-arg", f"n_action_steps={args.n_action_steps}", "--policy-python",
                 str(LR_VENV / "bin" / "python"), "--policy-workers", "1", "--workers", "2",
                 "--max-batch", str(max_batch), "--results-dir", str(out.parent), "--run-name", name,
                 "--no-report", "--no-progress"], work, OMP_NUM_THREADS="1")
    eps = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines() if x.strip()]
    errors = [e["error"] for e in eps if e["error"]]
    if errors:
        raise SystemExit(f"{name}: episode errors: {errors[:3]}")
    steps = sum(e["steps"] for e in eps)
    busy = sum(e["wall_time"] for e in eps) / 2
    return {"episodes": len(eps), "steps": steps, "calls": sum(-(-e["steps"] // args.n_action_steps) for e in eps),
            "wall": wall, "eps_per_s": len(eps) / busy, "steps_per_s": steps / busy}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default=None, help="folder for the recording, checkpoint and runs (kept; reused)")
    ap.add_argument("--record-per-task", type=int, default=2)
    ap.add_argument("--eval-per-task", type=int, default=2)
    ap.add_argument("--train-steps", type=int, default=20)
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--n-action-steps", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--checkpoint", default=None, help="a trained pretrained_model folder (nothing is recorded or "
                                                       "trained)")
    ap.add_argument("--eval-start", type=int, default=None, help="first evaluated sequence of each task "
                                                                 "(default: --record-per-task)")
    args = ap.parse_args()
    if not (LR_VENV / "bin" / "python").exists():
        raise SystemExit(".venv-lerobot is absent: `make install-lerobot` (docs/lerobot.md)")
    work = Path(args.work or REPO / "results" / "bench-lerobot-serving").resolve()
    work.mkdir(parents=True, exist_ok=True)
    ckpt = Path(args.checkpoint).resolve() if args.checkpoint else prepare(args, work)
    if not (ckpt / "config.json").exists() and not (ckpt / "pretrained_model").exists() and \
            not (ckpt / "checkpoints").exists():
        raise SystemExit(f"{ckpt}: not a LeRobot checkpoint (no config.json, pretrained_model/ or checkpoints/)")
    arms = {"batched (--max-batch 8)": 8, "one call at a time (--max-batch 1)": 1}
    got: dict[str, list[dict]] = {a: [] for a in arms}
    for r in range(args.rounds):
        order = list(arms) if r % 2 == 0 else list(reversed(arms))
        for a in order:
            got[a].append(evaluate(args, work, ckpt, f"r{r}-mb{arms[a]}", arms[a]))
    what = f"ACT {ckpt}" if args.checkpoint else f"ACT (tiny, {args.train_steps} steps)"
    print(f"LeRobot {what} served from .venv-lerobot, 2 CALVIN env workers, "
          f"{args.eval_per_task} episodes x {len(TASKS)} tasks, n_action_steps={args.n_action_steps}, "
          f"{args.rounds} round(s); {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs\n")
    print("| arm | episodes | env steps | policy calls | eval wall (s) | episodes/s | env steps/s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for a, rs in got.items():
        n = len(rs)
        print(f"| {a} | {sum(r['episodes'] for r in rs)} | {sum(r['steps'] for r in rs)} | "
              f"{sum(r['calls'] for r in rs)} | {sum(r['wall'] for r in rs) / n:.1f} | "
              f"{sum(r['eps_per_s'] for r in rs) / n:.3f} | {sum(r['steps_per_s'] for r in rs) / n:.1f} |")
    b, o = (sum(r["eps_per_s"] for r in got[a]) / len(got[a]) for a in arms)
    print(f"\nbatched / one at a time: {b / o:.2f}x episodes/s")


if __name__ == "__main__":
    main()
