"""Runner, store and resume on the in-memory toy suite (the real simulators have their own tests)."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from vla_bench.cli import main
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import read_results
from vla_bench.types import VlaBenchError

from conftest import EXPERT, TOY


def run(results_dir, **kw):
    args = dict(suite=TOY, policy=EXPERT, results_dir=str(results_dir), run_name="r", progress=False)
    args.update(kw)
    return evaluate(EvalConfig(**args))


def records(run_dir):
    return read_results(run_dir / "episodes.jsonl")


def test_in_process_and_two_workers_agree(results_dir):
    a = records(run(results_dir, workers=0, run_name="a", policy_options={"fail_every": 3}))
    b = records(run(results_dir, workers=2, run_name="b", policy_options={"fail_every": 3}))
    key = lambda rs: sorted((r.episode_id, r.success, r.subtasks_completed, r.steps) for r in rs)  # noqa: E731
    assert key(a) == key(b)
    assert len(a) == 20 and 0 < sum(r.success for r in a) < 20


def test_chunks_are_open_loop_and_stop_at_subtask_change(results_dir):
    rs = records(run(results_dir, workers=0, policy_options={"chunk": 50}))
    assert all(r.success for r in rs)  # leftover chunk actions are dropped when the subtask changes
    assert all(len(r.subtasks) == 3 for r in rs)


@pytest.mark.parametrize("mode", ["exit", "segv"])
def test_worker_crash_is_recorded_retried_once_and_run_completes(results_dir, mode):
    run_dir = run(results_dir, policy="vla_bench.testing:CrashPolicy", workers=2, episodes=6,
                  policy_options={"crash_on": [2], "mode": mode})
    rs = records(run_dir)
    crashed = [r for r in rs if r.episode_id == "ep002"]
    assert [r.attempt for r in crashed] == [1, 2]
    assert all("WorkerCrash" in r.error for r in crashed)
    if mode == "segv":
        assert "SIGSEGV" in crashed[0].error
    others = {r.episode_id for r in rs if r.episode_id != "ep002"}
    assert others == {f"ep00{i}" for i in (0, 1, 3, 4, 5)} and all(r.error is None for r in rs if r.episode_id in others)


def test_policy_exception_retried_and_second_attempt_counts(results_dir, tmp_path):
    run_dir = run(results_dir, policy="vla_bench.testing:CrashPolicy", workers=1, episodes=3,
                  policy_options={"crash_on": [1], "mode": "raise", "once_dir": str(tmp_path)})
    rs = [r for r in records(run_dir) if r.episode_id == "ep001"]
    assert len(rs) == 2 and "policy exploded on episode 1" in rs[0].error and rs[1].error is None


@pytest.mark.parametrize("kind, words", [("shape", "shape (5,)"), ("nan", "NaN"), ("inf", "inf")])
def test_bad_action_fails_the_episode_not_the_run(results_dir, kind, words):
    run_dir = run(results_dir, policy="vla_bench.testing:BadActionPolicy", workers=0, episodes=2,
                  policy_options={"kind": kind})
    rs = records(run_dir)
    assert len(rs) == 2 and all(words in r.error and r.attempt == 1 for r in rs)  # not retried


def test_resume_skips_finished_and_extends(results_dir):
    run(results_dir, workers=0, episodes=5)
    run(results_dir, workers=0, episodes=5)
    assert len(records(results_dir / "r")) == 5
    run(results_dir, workers=1, episodes=12)
    ids = [r.episode_id for r in records(results_dir / "r")]
    assert len(ids) == 12 == len(set(ids))


def test_resume_with_other_config_is_refused(results_dir):
    run(results_dir, workers=0, episodes=2)
    with pytest.raises(VlaBenchError, match="policy_config"):
        run(results_dir, workers=0, episodes=2, policy_options={"fail_every": 2})


def test_torn_last_line_is_repaired(results_dir):
    run_dir = run(results_dir, workers=0, episodes=3)
    with open(run_dir / "episodes.jsonl", "a") as f:
        f.write('{"episode_id": "ep003", "ind')
    assert len(records(run_dir)) == 3
    run(results_dir, workers=0, episodes=4)
    ids = [r.episode_id for r in records(run_dir)]
    assert ids == ["ep000", "ep001", "ep002", "ep003"]


def test_kill_9_mid_run_then_resume_is_exact(results_dir):
    cmd = [sys.executable, "-m", "vla_bench.cli", "eval", "--suite", TOY, "--suite-arg", "num_episodes=30",
           "--policy", EXPERT, "--policy-arg", "sleep=0.01", "--workers", "2", "--results-dir", str(results_dir),
           "--run-name", "k", "--no-progress", "--no-report"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = results_dir / "k" / "episodes.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and (not path.exists() or len(path.read_bytes().splitlines()) < 5):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(records(results_dir / "k"))
    assert 5 <= partial < 30
    assert subprocess.run(cmd, timeout=120).returncode == 0
    ids = [r.episode_id for r in records(results_dir / "k")]
    assert len(ids) == 30 == len(set(ids))


def test_cli_errors_are_clear(results_dir, capsys):
    base = ["eval", "--results-dir", str(results_dir), "--no-progress"]
    cases = [
        (["--suite", "nosuch"], "unknown suite 'nosuch'"),
        (["--suite", TOY, "--split", "nosplit"], "unknown split 'nosplit'"),
        (["--suite", TOY, "--policy", "nopolicy"], "unknown policy 'nopolicy'"),
        (["--suite", TOY, "--task", "sideways"], "unknown task(s) sideways"),
        (["--suite", TOY, "--policy", EXPERT, "--policy-arg", "speed=3"], "has no option(s) speed"),
        (["--suite", TOY, "--policy", "replay"], "needs option(s) path"),
        (["--suite", TOY, "--episodes", "0"], "--episodes must be >= 1"),
        (["--suite", TOY, "--policy-arg", "oops"], "write it as key=value"),
    ]
    for extra, words in cases:
        assert main(base + extra) == 2
        assert words in capsys.readouterr().err


def test_tasks_by_name_or_id():
    from vla_bench.runner import select_episodes
    from vla_bench.testing import ToySuite

    suite = ToySuite()
    names = suite.tasks("main")
    by_id = select_episodes(suite, "main", tasks=["1", "3"])
    by_name = select_episodes(suite, "main", tasks=[names[1], names[3]])
    assert [e.episode_id for e in by_id] == [e.episode_id for e in by_name]
    assert by_id and {e.task for e in by_id} == {names[1], names[3]}
    with pytest.raises(VlaBenchError, match=f"unknown task\\(s\\) {len(names)} .*ids? 0..{len(names) - 1}"):
        select_episodes(suite, "main", tasks=[str(len(names))])


def test_task_id_and_name_are_one_selection(results_dir):
    """A session given a task's id and one given its name record the same selection (the manifest keeps names)."""
    from vla_bench.testing import ToySuite

    name = ToySuite().tasks("main")[2]
    base = ["eval", "--suite", TOY, "--policy", EXPERT, "--results-dir", str(results_dir), "--run-name", "t",
            "--no-progress", "--episodes-per-task", "1"]
    assert main(base + ["--task", "2"]) == 0
    assert main(base + ["--task", name]) == 0
    manifest = json.loads((results_dir / "t" / "manifest.json").read_text())
    assert [s["tasks"] for s in manifest["selections"]] == [[name], [name]]
    assert [r.task for r in records(results_dir / "t")] == [name]


def test_list_episodes_json(capsys):
    assert main(["list", TOY, "--episodes", "--json"]) == 0
    eps = json.loads(capsys.readouterr().out)
    assert len(eps) == 20 and eps[0]["episode_id"] == "ep000" and len(eps[0]["subtasks"]) == 3


def test_gym_env_drives_a_suite():
    from vla_bench.gym_env import SuiteGymEnv

    env = SuiteGymEnv(TOY)
    obs, info = env.reset(options={"episode": 0})
    assert env.observation_space.contains(obs) and info["instruction"].startswith("go ")
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, info = env.step(env.action_space.sample() * 0)
        total += r
        done = term or trunc
    assert trunc and total == 0.0



def test_retry_errors_reruns_only_errored_episodes(results_dir, tmp_path):
    fixed = tmp_path / "fixed"
    kw = dict(policy="vla_bench.testing:CrashPolicy", workers=0, episodes=3,
              policy_options={"crash_on": [1], "mode": "raise", "until_file": str(fixed)})
    run_dir = run(results_dir, **kw)
    assert [(r.episode_id, r.attempt) for r in records(run_dir) if r.error] == [("ep001", 1), ("ep001", 2)]
    run(results_dir, **kw)
    assert len(records(run_dir)) == 4  # a plain resume keeps the exhausted error
    fixed.touch()
    run(results_dir, retry_errors=True, **kw)
    rs = records(run_dir)
    assert len(rs) == 5 and rs[-1].episode_id == "ep001" and rs[-1].error is None
