"""Results do not depend on worker count, episode order or resume (project issue #11), for every suite.

The same few cheap episodes (a scripted expert, state only) go through ``runner.evaluate`` with one worker,
two workers, one worker in reversed order, and as a resume (first episode alone, then the rest in a new
worker). Every per-episode result (success, subtasks completed, steps, per-subtask outcome, the suite's
metrics) must be equal.
"""
from __future__ import annotations

import importlib.util
import json
import os

import pytest

from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import final_results, read_results

try:
    from vla_bench.backends import LocalBackend
except ImportError:  # before the core split runner.py into backends.py
    from vla_bench.runner import LocalBackend

os.environ.setdefault("VLA_BENCH_ASSETS", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "assets"))


def _have(*modules: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in modules)


# suite -> evaluate() arguments: 3-4 episodes that end quickly under the suite's expert
CASES = {
    # three official sequences; the expert completes 5, 3 and 5 subtasks (320-490 steps each, ~1 s)
    "calvin": pytest.param(dict(suite="calvin", policy="calvin-expert", split="ABC_D", episodes=3),
                           marks=[pytest.mark.calvin,
                                  pytest.mark.skipif(not _have("pybullet"), reason="pybullet not installed")]),
    # three trials of one task (the case where trial order could matter), ~100 steps each
    "libero": pytest.param(dict(suite="libero", policy="libero-expert", split="libero_spatial", episodes=3),
                           marks=[pytest.mark.libero, pytest.mark.slow,
                                  pytest.mark.skipif(not _have("robosuite", "libero"), reason="LIBERO not installed")]),
    # three layouts of one 60-step task in one env (two successes, one failure)
    "simpler": pytest.param(dict(suite="simpler", policy="simpler-expert", tasks=["PutSpoonOnTableClothInScene-v1"],
                                 episodes=3),
                            marks=[pytest.mark.simpler, pytest.mark.slow,
                                   pytest.mark.skipif(not _have("mani_skill"), reason="mani_skill not installed")]),
}


class ReversedOrder:
    """One worker process that receives the episodes last-first (the runner keeps the suite's order)."""

    def __init__(self):
        self.inner = LocalBackend(1)

    def run(self, job, episodes, on_result, *args, **kwargs):
        return self.inner.run(job, list(episodes)[::-1], on_result, *args, **kwargs)


def _records(run_dir):
    return read_results(run_dir / "episodes.jsonl")


def _key(records):
    out = {}
    for r in final_results(records):
        assert r.error is None, f"{r.episode_id}: {r.error}"
        out[r.episode_id] = (r.success, r.subtasks_completed, r.steps,
                             [(s.name, s.success, s.steps) for s in r.subtasks],
                             json.dumps(r.metrics, sort_keys=True))  # e.g. SimplerEnv's first_success_step
    return out


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_results_independent_of_workers_order_and_resume(case, tmp_path):
    def run(name, backend=None, **over):
        cfg = EvalConfig(**{**case, **over}, results_dir=str(tmp_path), run_name=name, progress=False)
        return evaluate(cfg, backend)

    w1 = _records(run("w1", workers=1))
    one = _key(w1)
    assert len(one) == case["episodes"]
    two = _key(_records(run("w2", workers=2)))
    rev = _records(run("rev", backend=ReversedOrder()))
    assert [r.episode_id for r in rev] == [r.episode_id for r in w1][::-1], "the reversed run ran last-first"
    rev = _key(rev)
    run("resume", workers=1, episodes=1)  # an interrupted run ...
    resumed = _key(_records(run("resume", workers=1)))  # ... resumed: the rest run in a new worker
    assert one == two, "1 vs 2 workers"
    assert one == rev, "in order vs reversed"
    assert one == resumed, "whole run vs resume"


# suite -> (evaluate() arguments, images read per episode at least): a chunk-10 policy that reads its camera
LAZY_CASES = {
    "calvin": pytest.param(dict(suite="calvin", split="ABC_D", episodes=1), marks=[
        pytest.mark.calvin, pytest.mark.skipif(not _have("pybullet"), reason="pybullet not installed")]),
    "libero": pytest.param(dict(suite="libero", split="libero_spatial", episodes=1, suite_options={"image_size": 64}),
                           marks=[pytest.mark.libero, pytest.mark.slow, pytest.mark.skipif(
                               not _have("robosuite", "libero"), reason="LIBERO not installed")]),
    "simpler": pytest.param(dict(suite="simpler", tasks=["PutSpoonOnTableClothInScene-v1"], episodes=1),
                            marks=[pytest.mark.simpler, pytest.mark.slow,
                                   pytest.mark.skipif(not _have("mani_skill"), reason="mani_skill not installed")]),
}


@pytest.mark.parametrize("case", list(LAZY_CASES.values()), ids=list(LAZY_CASES))
def test_lazy_frames_give_the_same_episodes_as_reading_every_frame(case, tmp_path):
    """Frames are rendered when read: a chunked deterministic policy that looks at its camera (one frame in 10)
    sees the same frames, acts the same and gets the same episode as in a run whose video reads every frame."""
    logs, keys = {}, {}
    for name, video in (("lazy", False), ("every-frame", True)):
        log = tmp_path / f"{name}.log"
        cfg = EvalConfig(**case, policy="vla_bench.testing:ImageChunks", policy_options={"log": str(log)},
                         video=video, results_dir=str(tmp_path), run_name=name, progress=False, workers=1)
        evaluate(cfg)
        keys[name], logs[name] = _key(_records(tmp_path / name)), log.read_text().splitlines()
    steps = [int(line.split()[1]) for line in logs["lazy"]]
    assert len(steps) >= 5 and steps[:3] == [0, 10, 20], steps[:5]  # one read in 10
    assert logs["lazy"] == logs["every-frame"]
    assert keys["lazy"] == keys["every-frame"]
    assert list((tmp_path / "every-frame" / "videos").glob("*.mp4"))
