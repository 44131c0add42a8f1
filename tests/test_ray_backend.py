"""The Ray backend on a real two-node Ray cluster on 127.0.0.1 (ray.cluster_utils.Cluster)."""
import json
import threading
import time

import pytest

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from vla_bench.ray_backend import RayBackend  # noqa: E402
from vla_bench.report import build_tables, load_runs, to_markdown  # noqa: E402
from vla_bench.runner import EvalConfig, evaluate  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.calvin]
MB = 1 << 20


@pytest.fixture(scope="module")
def cluster():
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": 80 * MB})
    ray.init(address=c.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield c
    ray.shutdown()
    c.shutdown()


def final(run):
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    last = {}
    for r in rows:
        last[r["episode_id"]] = r
    return rows, {k: (r["success"], r["subtasks_completed"], r["steps"]) for k, r in last.items()}


def cfg(tmp_path, name, backend, episodes, workers=2, **kw):
    return EvalConfig(suite="calvin", policy="calvin-expert", episodes=episodes, workers=workers, backend=backend,
                      results_dir=str(tmp_path), run_name=name, progress=False, **kw)


def test_losing_a_node_loses_only_its_in_flight_episodes(cluster, tmp_path):
    node = cluster.add_node(num_cpus=2, object_store_memory=80 * MB)
    cluster.wait_for_nodes()
    local = evaluate(cfg(tmp_path, "local", "local", 6))
    run_dir = tmp_path / "ray"

    def kill_node_after_first_result():
        deadline = time.time() + 300
        while time.time() < deadline:
            p = run_dir / "episodes.jsonl"
            if p.exists() and p.read_text().count("\n") >= 1:
                cluster.remove_node(node)
                return
            time.sleep(0.2)

    killer = threading.Thread(target=kill_node_after_first_result, daemon=True)
    killer.start()
    ray_run = evaluate(cfg(tmp_path, "ray", "ray", 6), backend=RayBackend(2))
    killer.join(5)
    rows, results = final(ray_run)
    assert results == final(local)[1] and len(results) == 6  # every episode, same results
    lost = [r for r in rows if r["error"]]
    assert all(r["metrics"]["error_kind"] == "node_lost" for r in lost)
    assert len(rows) == 6 + len(lost)  # each lost attempt recorded once, next to its retry
    strip = lambda md: "\n".join(line for line in md.splitlines() if "(ray)" not in line and "(local)" not in line)
    a, b = (to_markdown(build_tables(load_runs([p]))).replace(p.name, "RUN") for p in (local, ray_run))
    assert strip(a).replace("local", "X") == strip(b).replace("ray", "X")


def test_a_ray_run_and_a_local_run_resume_into_each_other_with_a_served_policy(cluster, tmp_path):
    cluster.add_node(num_cpus=3, object_store_memory=80 * MB)  # the policy actor takes one CPU
    cluster.wait_for_nodes()
    first = evaluate(cfg(tmp_path, "mixed", "ray", 2, policy_workers=1), backend=RayBackend(2))
    manifest = json.loads((first / "manifest.json").read_text())
    assert manifest["policy_built"]["class"] == "CalvinExpertPolicy"
    again = evaluate(cfg(tmp_path, "mixed", "local", 4, workers=1))
    rows, results = final(again)
    assert len(rows) == 4 and len(results) == 4  # the two Ray episodes were not rerun
    direct = evaluate(cfg(tmp_path, "direct", "local", 4, workers=1))
    assert final(direct)[1] == results


def test_an_unreachable_ray_address_is_a_clear_error_not_a_hang(tmp_path):
    from vla_bench.cli import main

    t0 = time.time()
    code = main(["eval", "--suite", "vla_bench.testing:ToySuite", "--policy", "vla_bench.testing:ToyExpert",
                 "--backend", "ray", "--ray-address", "127.0.0.1:1", "--results-dir", str(tmp_path), "--no-progress"])
    assert code == 2 and time.time() - t0 < 30
