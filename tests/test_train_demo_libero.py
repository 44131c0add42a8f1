"""`make train-demo-libero` in miniature, through the Makefile itself: record one LIBERO-Goal expert episode from
a held-out init state, train a tiny UD-VLA on it, evaluate it and the floors on the official trial 0, report and
compare; run again and every stage resumes (nothing is recorded, trained or evaluated twice); the recorded init
state is refused to the checkpoint."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("libero")

pytestmark = [pytest.mark.libero, pytest.mark.udvla, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
TINY = ("--set steps=3 --set vq_steps=10 --set vq_batch=8 --set hidden_size=32 --set layers=1 --set heads=2 "
        "--set kv_heads=1 --set intermediate_size=64 --set batch_size=2 --set warmup=1 --set fast_vocab=128 "
        "--set checkpoint_every=3 --set threads=1")
FLOORS = ("random", "zero", "constant", "mean-trajectory", "blind-udvla")


def _make(target: str, out: Path, **extra: str) -> subprocess.CompletedProcess:
    args = {"LIBERO_DIR": str(out), "LIBERO_TASKS": "turn_on_the_stove", "LIBERO_REC": "10:11", "LIBERO_EVAL": "0:1",
            "LIBERO_RENDER": "64", "LIBERO_WORKERS": "1", "LIBERO_TRAIN_ARGS": TINY, "TRAIN_STEPS_DECODE": "2",
            **extra}
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(["make", "--no-print-directory", "-C", str(ROOT), target,
                           *(f"{k}={v}" for k, v in args.items())], capture_output=True, text=True, env=env,
                          timeout=1500)


def _episodes(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip()]


def test_libero_recipe_end_to_end_resumes_and_keeps_episodes_disjoint(tmp_path):
    out = tmp_path / "demo"
    r = _make("train-demo-libero", out)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

    info = json.loads((out / "data" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and set(info["features"]) >= {"observation.images.agentview",
                                                                        "observation.images.wrist"}
    meta = json.loads((out / "ckpt" / "udvla.json").read_text())
    trained_on = meta["policy"]["training_data"]["episode_ids"]
    assert trained_on == ["t07_e10"]  # turn_on_the_stove is task 7 of libero_goal; init state 10

    runs = {name: out / "eval" / name for name in ("udvla", *FLOORS)}
    for name, run in runs.items():
        eps = _episodes(run)
        assert len(eps) == 1 and eps[0]["error"] is None, (name, eps)
        man = json.loads((run / "manifest.json").read_text())
        assert any("render_size=64" in d for d in man["deviations"]), (name, man["deviations"])
    # every arm ran the same episode: the evaluated trial, never the recorded init state
    ids = {name: _episodes(run)[0]["episode_id"] for name, run in runs.items()}
    assert len(set(ids.values())) == 1 and ids["udvla"] not in trained_on
    report = (out / "report" / "report.md").read_text()
    for label in ("udvla", "constant", "mean-trajectory", "blind(udvla)", "random", "zero"):
        assert label in report
    for f in FLOORS:
        assert "McNemar" in (out / "compare" / f / "compare.md").read_text()

    # run again: every stage finds its work done (the same episode lines, the same checkpoint step)
    before = {name: (run / "episodes.jsonl").read_bytes() for name, run in runs.items()}
    r = _make("train-demo-libero", out)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert {name: (run / "episodes.jsonl").read_bytes() for name, run in runs.items()} == before
    assert json.loads((out / "ckpt" / "udvla.json").read_text())["policy"]["trained_steps"] == 3

    # the recorded init state is refused to this checkpoint, with a message and no traceback
    r = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "libero", "--split", "libero_goal",
                        "--suite-arg", "image_size=64", "--task", "turn_on_the_stove", "--episode-range-per-task",
                        "10:11", "--policy", "udvla", "--policy-arg", f"checkpoint={out / 'ckpt'}", "--workers", "0",
                        "--results-dir", str(tmp_path / "refused"), "--no-report"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode != 0 and "training data" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
