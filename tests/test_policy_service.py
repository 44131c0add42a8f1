"""The batched policy service: one model, many env workers; results equal to the unbatched path."""
import json
import os
import time

import numpy as np
import pytest

from vla_bench.policy import Session
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.service import Batcher, PolicyServiceError
from vla_bench.testing import BatchingToyExpert, ToySuite

TOY = "vla_bench.testing:ToySuite"
POLICY = "vla_bench.testing:BatchingToyExpert"


def episodes(run):
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    return {r["episode_id"]: (r["success"], r["subtasks_completed"], r["steps"]) for r in rows if r["error"] is None}


def test_batched_service_with_four_env_workers_equals_the_unbatched_path(tmp_path):
    log = tmp_path / "batches.txt"
    base = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 12}, workers=1,
                               results_dir=str(tmp_path / "direct"), progress=False))
    served = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 12}, workers=4,
                                 policy_workers=1, max_batch=4, max_wait_ms=30,
                                 policy_options={"base_ms": 5, "log": str(log)},
                                 results_dir=str(tmp_path / "served"), progress=False))
    assert episodes(base) == episodes(served) and len(episodes(base)) == 12
    sizes = [int(x) for x in log.read_text().split()]
    assert max(sizes) > 1, "the service never batched requests of different env workers"
    manifest = json.loads((served / "manifest.json").read_text())
    assert manifest["policy_built"]["class"] == "BatchingToyExpert"


def test_a_crashed_policy_service_is_restarted_and_its_episode_retried(tmp_path):
    run = evaluate(EvalConfig(suite=TOY, policy=POLICY, suite_options={"num_episodes": 6}, workers=2,
                              policy_workers=1, policy_options={"crash_on": 2, "once_dir": str(tmp_path)},
                              results_dir=str(tmp_path), progress=False))
    rows = [json.loads(line) for line in open(run / "episodes.jsonl")]
    ep2 = [r for r in rows if r["episode_id"] == "ep002"]
    assert len(ep2) == 2 and ep2[0]["error"] and "PolicyServiceError" in ep2[0]["error"]
    assert ep2[1]["error"] is None and ep2[1]["attempt"] == 2
    assert len(episodes(run)) == 6


def test_batcher_flushes_when_every_open_session_waits_and_isolates_a_failing_session():
    class Flaky(BatchingToyExpert):
        def act_batch(self, sessions, observations):
            if any(s.episode.index == 1 for s in sessions):
                raise RuntimeError("bad input for episode 1")
            return super().act_batch(sessions, observations)

    suite = ToySuite(num_episodes=3)
    env = suite.make_env(__import__("vla_bench.suite", fromlist=["EnvConfig"]).EnvConfig(privileged=True))
    b = Batcher(Flaky(), max_batch=8, max_wait_ms=1000)
    obs = {}
    for ep in suite.episodes("main"):
        obs[ep.episode_id] = env.reset(ep)
        b.reset(ep.episode_id, ep, env.action_spec)
    b.submit("a", 1, "ep000", obs["ep000"])
    assert b.due(time.monotonic()) > 0.5  # two open sessions are not waiting yet
    b.submit("b", 2, "ep001", obs["ep001"])
    b.submit("c", 3, "ep002", obs["ep002"])
    assert b.due(time.monotonic()) == 0.0
    replies = {r[0]: r for r in b.run()}
    assert replies["a"][2] == "action" and replies["c"][2] == "action"
    assert replies["b"][2] == "error" and "bad input" in replies["b"][3][1]


def test_a_late_reply_is_never_taken_for_a_later_step(tmp_path):
    import multiprocessing as mp

    from vla_bench.service import ServedPolicy, ServiceConfig, serve_forever

    addr = str(tmp_path / "p.sock")
    cfg = ServiceConfig(addr, b"k" * 16, max_batch=1, max_wait_ms=0)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=serve_forever, args=(POLICY, {"base_ms": 300}, cfg, child), daemon=True)
    proc.start()
    try:
        assert parent.recv()[0] == "ready"
        policy = ServedPolicy(addr, cfg.authkey, timeout=0.1)
        suite = ToySuite(num_episodes=2)
        from vla_bench.suite import EnvConfig

        env = suite.make_env(EnvConfig(privileged=True))
        ep = suite.episodes("main")[0]
        o1 = env.reset(ep)
        session = Session.start(ep, env.action_spec)
        policy.timeout = None
        policy.reset(session)
        policy.timeout = 0.1
        with pytest.raises(PolicyServiceError, match="did not answer"):
            policy.act(session, o1)  # times out; its reply arrives later
        o2 = env.step(np.array([1.0, 0.0, 1.0])).obs  # the world moved on
        policy.timeout = 5
        a2 = policy.act(session, o2)
        want = BatchingToyExpert().act_batch([Session.start(ep, env.action_spec, "x")], [o2])
        assert np.allclose(a2, want[0]), "the late reply to the first request was applied to the second"
    finally:
        parent.send(None)
        proc.join(5)
        if proc.is_alive():
            proc.kill()


def test_policy_workers_need_worker_processes(tmp_path):
    from vla_bench.types import VlaBenchError

    with pytest.raises(VlaBenchError, match="needs env worker processes"):
        evaluate(EvalConfig(suite=TOY, policy=POLICY, workers=0, policy_workers=1, results_dir=str(tmp_path),
                            progress=False))


def test_a_policy_server_gone_for_good_stops_the_run_and_lost_episodes_are_not_failures(tmp_path):
    from vla_bench.adapters.remote.server import PolicyServer
    from vla_bench.report import build_tables, load_runs
    from vla_bench.testing import ToyExpert
    from vla_bench.types import VlaBenchError

    srv = PolicyServer(ToyExpert(), port=0).start()
    url = srv.url
    marker = tmp_path / "stop"

    cfg = EvalConfig(suite=TOY, policy="remote", suite_options={"num_episodes": 12}, workers=0,
                     policy_options={"url": url, "reconnect_timeout": 0.5, "timeout": 2}, results_dir=str(tmp_path),
                     run_name="r", progress=False)
    from vla_bench import runner

    orig = runner._SameFailureGuard.check

    def check(self, result):  # the server goes away for good once two episodes are recorded
        if result.error is None and not marker.exists() and len([1 for line in open(tmp_path / "r" / "episodes.jsonl")]) >= 2:
            marker.touch()
            srv.stop()
        orig(self, result)

    runner._SameFailureGuard.check = check
    try:
        with pytest.raises(VlaBenchError, match="lost to infrastructure"):
            evaluate(cfg)
    finally:
        runner._SameFailureGuard.check = orig
    rows = [json.loads(line) for line in open(tmp_path / "r" / "episodes.jsonl")]
    ok = [r for r in rows if r["error"] is None]
    lost = [r for r in rows if r["error"]]
    assert len(ok) >= 2 and lost and all(r["metrics"]["error_kind"] == "service" for r in lost)
    table = build_tables(load_runs([tmp_path / "r"]))[0]
    assert table.frame.iloc[0]["N"] == len({r["episode_id"] for r in ok})  # lost episodes are not counted
    assert any("lost to infrastructure" in n for n in table.notes)
