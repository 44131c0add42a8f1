"""--policy-python: the policy services run under another interpreter (a model's own venv, e.g. one whose
framework pins another torch) and are still batched and served to our env workers. The other venv here is
.venv-core (``make test`` builds it): vla-bench's core and the remote extra, no torch."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from vla_bench.runner import EvalConfig, evaluate
from vla_bench.types import VlaBenchError

REPO = Path(__file__).resolve().parent.parent
CORE_PY = REPO / ".venv-core" / "bin" / "python"
TOY = "vla_bench.testing:ToySuite"
POLICY = "vla_bench.testing:BatchingToyExpert"

pytestmark = pytest.mark.skipif(not CORE_PY.exists(), reason=".venv-core is absent: run `make .venv-core/.stamp` "
                                "(make test builds it) for the second, torch-free interpreter")


def episodes(run):
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    return {r["episode_id"]: (r["success"], r["subtasks_completed"], r["steps"], r["attempt"]) for r in rows
            if r["error"] is None}


def test_the_core_and_serve_import_without_torch():
    code = ("import vla_bench.cli, vla_bench.service, vla_bench.adapters.remote.server; import importlib.util; "
            "assert importlib.util.find_spec('torch') is None")
    subprocess.run([str(CORE_PY), "-c", code], check=True, cwd="/")  # the editable install, not the cwd
    out = subprocess.run([str(REPO / ".venv-core" / "bin" / "vla-bench"), "serve", "--help"], capture_output=True,
                         text=True, check=True)
    assert "--policy" in out.stdout


def test_a_service_under_another_interpreter_gives_the_in_process_results(tmp_path):
    log = tmp_path / "batches.txt"
    base = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 8}, workers=1,
                               results_dir=str(tmp_path / "direct"), progress=False))
    other = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 8}, workers=2,
                                policy_workers=1, policy_python=str(CORE_PY), max_wait_ms=30,
                                policy_options={"base_ms": 5, "log": str(log)},
                                results_dir=str(tmp_path / "other"), progress=False))
    assert episodes(base) == episodes(other) and len(episodes(base)) == 8
    assert max(int(x) for x in log.read_text().split()) > 1, "the service never batched the two workers"
    built = json.loads((other / "manifest.json").read_text())["policy_built"]
    assert built["interpreter"] == {"path": str(CORE_PY), "python": sys.version.split()[0]}
    assert built["class"] == "BatchingToyExpert"
    assert "interpreter" not in json.loads((base / "manifest.json").read_text())["policy_built"]


def test_a_crashed_service_under_another_interpreter_is_restarted(tmp_path):
    run = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 4}, workers=2,
                              policy_workers=1, policy_python=str(CORE_PY),
                              policy_options={"crash_on": 2, "once_dir": str(tmp_path)},
                              results_dir=str(tmp_path), progress=False))
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    ep2 = [r for r in rows if r["episode_id"] == "ep002"]
    assert len(ep2) == 2 and "PolicyServiceError" in ep2[0]["error"] and ep2[1]["error"] is None
    assert len(episodes(run)) == 4


def test_a_bad_policy_python_is_a_one_line_error_before_any_episode(tmp_path):
    with pytest.raises(VlaBenchError, match="no executable file there"):
        EvalConfig(suite=TOY, policy=POLICY, workers=2, policy_workers=1, policy_python=str(tmp_path / "nope"))
    with pytest.raises(VlaBenchError, match="needs --policy-workers"):
        EvalConfig(suite=TOY, policy=POLICY, workers=2, policy_python=str(CORE_PY))
    # an interpreter without vla-bench (run outside the repo, so the cwd does not provide it)
    bare = subprocess.run([str(CORE_PY), "-c", "import sys; print(sys.base_prefix)"], capture_output=True,
                          text=True, check=True).stdout.strip()
    base_py = Path(bare) / "bin" / "python3.11"
    out = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", TOY, "--policy", POLICY,
                          "--workers", "2", "--policy-workers", "1", "--policy-python", str(base_py),
                          "--results-dir", str(tmp_path / "r")], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(base_py) in lines[0] and "cannot import vla_bench" in lines[0], out.stderr
    assert "pip install -e" in lines[0] and not (tmp_path / "r").exists()
