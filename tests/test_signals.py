"""SIGTERM ends a run like Ctrl-C: a message, exit 130, finished episodes kept, and no worker left behind."""
import json
import os
import signal
import subprocess
import sys
import time


def _children(pid):
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_sigterm_is_handled_like_ctrl_c_and_workers_die_with_the_driver(tmp_path):
    cmd = [sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "vla_bench.testing:ToySuite",
           "--policy", "vla_bench.testing:ToyExpert", "--policy-arg", "sleep=0.05", "--suite-arg",
           "num_episodes=200", "--workers", "2", "--results-dir", str(tmp_path), "--run-name", "r", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    episodes = tmp_path / "r" / "episodes.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and not (episodes.exists() and episodes.read_text().count("\n") >= 2):
        time.sleep(0.1)
    workers = [c for c in _children(proc.pid)]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "resume" in err
    assert "Traceback" not in err
    done = [json.loads(line) for line in episodes.read_text().splitlines()]
    assert len(done) >= 2 and all(r["error"] is None for r in done)
    time.sleep(1)
    assert not [w for w in workers if os.path.exists(f"/proc/{w}") and
                open(f"/proc/{w}/stat").read().split()[2] != "Z"], "a worker outlived its driver"


def test_a_killed_driver_takes_its_workers_along(tmp_path):
    cmd = [sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "vla_bench.testing:ToySuite",
           "--policy", "vla_bench.testing:ToyExpert", "--policy-arg", "sleep=0.05", "--suite-arg",
           "num_episodes=200", "--workers", "2", "--results-dir", str(tmp_path), "--run-name", "r", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    episodes = tmp_path / "r" / "episodes.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and not (episodes.exists() and episodes.read_text().count("\n") >= 1):
        time.sleep(0.1)
    workers = _children(proc.pid)
    assert workers
    proc.kill()
    proc.wait()
    time.sleep(2)
    alive = [w for w in workers if os.path.exists(f"/proc/{w}") and open(f"/proc/{w}/stat").read().split()[2] != "Z"]
    assert not alive, f"workers {alive} outlived a kill -9 of their driver"


def test_simulator_banners_do_not_reach_the_progress_bar(tmp_path):
    """PyBullet prints its build time and argv[0] to stderr from C in every worker, under tqdm's bar."""
    env = {**os.environ, "VLA_BENCH_ASSETS": os.environ.get("VLA_BENCH_ASSETS", "")}
    out = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "calvin", "--policy", "zero",
                          "--episodes", "2", "--workers", "2", "--results-dir", str(tmp_path), "--no-report"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "pybullet build time" not in out.stderr and "argv[0]" not in out.stderr
    assert "calvin" in out.stderr  # the bar itself is there
