"""Retries as documented: a policy exception is retried on a FRESH worker process, attempt numbers continue
across a resume, and a run whose first episodes all fail the same way stops with the reason."""
import json
import os
import sys

import pytest

from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import RunStore
from vla_bench.testing import ToyExpert
from vla_bench.types import EpisodeResult, VlaBenchError

TOY = "vla_bench.testing:ToySuite"


class PidLogger(ToyExpert):
    """Raises on the first attempt of episode 1 and logs the pid of every process that acts."""

    def __init__(self, log: str = "", marker: str = ""):
        super().__init__()
        self.log, self.marker = log, marker

    def act(self, obs):
        with open(self.log, "a") as f:
            f.write(f"{self.episode.index} {os.getpid()}\n")
        if self.episode.index == 1 and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            raise RuntimeError("first attempt fails")
        return super().act(obs)


def test_a_policy_exception_is_retried_on_a_fresh_worker(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PidLogger", PidLogger)
    log, marker = tmp_path / "pids.txt", tmp_path / "m"
    run = evaluate(EvalConfig(suite=TOY, policy=f"{__name__}:PidLogger", suite_options={"num_episodes": 3},
                              policy_options={"log": str(log), "marker": str(marker)}, workers=1,
                              results_dir=str(tmp_path), progress=False))
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    ep1 = [r for r in rows if r["episode_id"] == "ep001"]
    assert [r["attempt"] for r in ep1] == [1, 2] and ep1[0]["error"] and ep1[1]["error"] is None
    pids = {}
    for line in log.read_text().split("\n")[:-1]:
        i, pid = map(int, line.split())
        pids.setdefault(i, []).append(pid)
    first_attempt_pid = pids[1][0]
    assert all(p != first_attempt_pid for p in pids[1][1:]), "the retry ran in the worker that failed"


def test_attempt_numbers_continue_after_a_kill_between_attempts(tmp_path):
    cfg = EvalConfig(suite=TOY, policy="vla_bench.testing:ToyExpert", suite_options={"num_episodes": 2},
                     workers=0, results_dir=str(tmp_path), run_name="r", progress=False)
    from vla_bench.runner import prepare

    *_, manifest, run_dir = prepare(cfg)
    store = RunStore.open(run_dir, manifest)  # as a driver killed after attempt 1 failed would leave it
    store.append(EpisodeResult("ep000", 0, "x", False, attempt=1, error="WorkerCrash: killed",
                               metrics={"error_kind": "crash"}))
    store.close()
    evaluate(cfg)
    rows = [json.loads(line) for line in open(run_dir / "episodes.jsonl")]
    assert [(r["episode_id"], r["attempt"]) for r in rows if r["episode_id"] == "ep000"] == [("ep000", 1), ("ep000", 2)]
    evaluate(EvalConfig(**{**cfg.__dict__, "retry_errors": True}))
    assert len([json.loads(line) for line in open(run_dir / "episodes.jsonl")]) == len(rows)  # nothing to redo


def test_a_policy_that_cannot_work_stops_the_run(tmp_path, capsys):
    from vla_bench.cli import main

    code = main(["eval", "--suite", TOY, "--policy", "vla_bench.testing:CrashPolicy", "--policy-arg",
                 "mode=raise", "--policy-arg", "crash_on=[0,1,2,3,4,5,6,7,8,9]", "--workers", "0",
                 "--results-dir", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "first 3 episodes all failed the same way" in err
    rows = (tmp_path / "toy-main-vla_bench.testing-CrashPolicy" / "episodes.jsonl").read_text().splitlines()
    assert len(rows) <= 6  # 3 episodes x 2 attempts, not 20 x 2
    assert main(["eval", "--suite", TOY, "--policy", "os:getcwd", "--workers", "1", "--results-dir",
                 str(tmp_path), "--no-progress"]) == 2
    assert "is not a policy" in capsys.readouterr().err


def test_an_in_process_timeout_is_refused_with_a_message(tmp_path):
    with pytest.raises(VlaBenchError, match="episode-timeout needs worker processes"):
        evaluate(EvalConfig(suite=TOY, policy="vla_bench.testing:ToyExpert", workers=0, episode_timeout=5,
                            results_dir=str(tmp_path), progress=False))
