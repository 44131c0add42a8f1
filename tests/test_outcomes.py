"""Failure outcomes on real rollouts (CALVIN, LIBERO, SimplerEnv) and the breakdown in report and compare."""
import json

import numpy as np
import pytest

from fake_runs import fake_run
from vla_bench.compare import compare_runs
from vla_bench.outcome import MotionWatch, outcome_of, transitions
from vla_bench.report import build_tables, load_runs, to_markdown
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import read_results
from vla_bench.types import EpisodeResult


def _eval(tmp_path, name, **kw):
    args = dict(results_dir=str(tmp_path), run_name=name, progress=False, workers=0)
    args.update(kw)
    run = evaluate(EvalConfig(**args))
    return run, sorted(read_results(run / "episodes.jsonl"), key=lambda r: r.index)


def test_motion_watch():
    w = MotionWatch(window=5)
    for x in np.linspace(0, 0.1, 10):
        w.add([x, 0, 0], 0.0)
    assert w.metrics()["arm_motion"] == "moving"
    for _ in range(5):
        w.add([0.1, 0, 0], 0.0)
    assert w.metrics()["arm_motion"] == "stalled"
    w.add([0.1, 0, 0], 0.5)  # the gripper moved
    assert w.metrics()["arm_motion"] == "moving"


def test_calvin_random_failures_are_nothing_or_wrong_subtask(tmp_path):
    run, rs = _eval(tmp_path, "rnd", suite="calvin", policy="random", episodes=3)
    assert rs and not any(r.success for r in rs)
    for r in rs:
        m = r.metrics
        assert m["outcome"] in ("wrong_subtask", "nothing_moving", "nothing_stalled"), m
        assert (m["outcome"] == "wrong_subtask") == bool(m["wrong_tasks"])
        assert m["failed_subtask"] not in m["wrong_tasks"]
        assert m["arm_motion"] in ("moving", "stalled")
    md = to_markdown(build_tables(load_runs([run])))
    assert "CALVIN: why chains failed, per failed subtask" in md and "Wrong subtask" in md
    # a policy that does nothing: nothing happened, and its arm is still
    _, zs = _eval(tmp_path, "zero", suite="calvin", policy="zero", episodes=1)
    assert zs[0].metrics["outcome"] == "nothing_stalled" and zs[0].metrics["arm_motion"] == "stalled"


try:
    from vla_bench.suites.libero.expert import LiberoExpertPolicy
    from vla_bench.suites.libero.motions import CLOSE
except Exception:  # LIBERO not installed
    LiberoExpertPolicy = object
    CLOSE = 1.0


class ExpertThenFreeze(LiberoExpertPolicy):
    """The LIBERO expert until its first lift is done, then the arm holds still with the gripper closed."""

    def reset(self, episode, action_spec):
        super().reset(episode, action_spec)
        self.seen_lift, self.frozen = False, False

    def act(self, obs):
        if not self.frozen:
            a = super().act(obs)
            lifting = ":lift" in self.phase
            if self.seen_lift and not lifting:
                self.frozen = True
            self.seen_lift |= lifting
            if not self.frozen:
                return a
        return np.array([0, 0, 0, 0, 0, 0, CLOSE], dtype=np.float64)


def test_libero_grasped_but_not_placed_is_reported_as_such(tmp_path):
    import importlib.util

    if importlib.util.find_spec("libero") is None:
        pytest.skip("LIBERO is not installed")
    run, rs = _eval(tmp_path, "freeze", suite="libero", split="libero_object",
                    policy="test_outcomes:ExpertThenFreeze", episodes=1)
    m = rs[0].metrics
    assert not rs[0].success and rs[0].error is None
    assert m["outcome"] == "lifted" and m["goal_holds"] == [False] and m["goal_stages"] == ["lifted"]
    assert m["outcome_object"] in m["goal"][0] and m["arm_motion"] == "stalled"
    md = to_markdown(build_tables(load_runs([run])))
    assert "LIBERO: why episodes failed, per task" in md
    row = next(line for line in md.splitlines() if "| all " in line and "ExpertThenFreeze" in line)
    assert "Lifted, not placed" in md and "1 (100%)" in row
    # the expert itself: success, every goal predicate holds, no failure outcome
    _, ok = _eval(tmp_path, "expert", suite="libero", split="libero_object", policy="libero-expert", episodes=1)
    assert ok[0].success and ok[0].metrics["goal_holds"] == [True] and "outcome" not in ok[0].metrics
    assert ok[0].metrics["goal_stages"] == ["at_target"]


def test_simpler_random_never_grasps(tmp_path):
    import importlib.util

    if importlib.util.find_spec("mani_skill") is None:  # not imported here: the suite sets its asset path first
        pytest.skip("ManiSkill is not installed")
    run, rs = _eval(tmp_path, "srnd", suite="simpler", policy="random", episodes=1)
    m = rs[0].metrics
    assert not rs[0].success and m["outcome"] == "not_grasped" and m["ever_grasped"] is False
    assert "SimplerEnv-WidowX: why episodes failed" in to_markdown(build_tables(load_runs([run])))


# ------------------------------------------------------------------------------------------ report and compare

def _results(outcomes):
    out = []
    for i, o in enumerate(outcomes):
        out.append(EpisodeResult(f"t{i % 2}_e{i:02d}", i, f"task {i % 2}", o == "success", steps=10,
                                 error="RuntimeError: boom" if o == "error" else None,
                                 metrics={} if o in ("success", "error") else
                                 {"outcome": o, "arm_motion": "stalled" if o == "reached" else "moving"}))
    return out


A = ["not_reached", "not_reached", "reached", "grasped", "success", "lifted", "error", "success"]
B = ["reached", "success", "reached", "success", "success", "at_target", "not_reached", "success"]


def test_outcome_table_counts_and_compare_moves(tmp_path):
    ra = fake_run(tmp_path / "A", "libero", "libero_object", "pa", _results(A), fingerprint="f")
    rb = fake_run(tmp_path / "B", "libero", "libero_object", "pb", _results(B), fingerprint="f")
    runs = load_runs([ra, rb])
    table = next(t for t in build_tables(runs) if t.name == "libero_outcomes")
    every = next(d for d in table.data if d["Method"] == "pa" and d["Task"] == "all")
    assert every["N"]["value"] == 8 and every["Object not reached"]["count"] == 2
    assert every["Error"]["count"] == 1 and every["Success"]["count"] == 2
    assert every["Arm stalled (of failures)"]["count"] == 1 and every["Arm stalled (of failures)"]["n"] == 5
    assert sum(d["N"]["value"] for d in table.data if d["Method"] == "pa" and d["Task"] != "all") == 8
    # compare: where B's failures went relative to A's
    c = compare_runs(*runs)
    moves = c.to_dict()["outcomes"]
    assert moves["counts"]["not_reached"] == {**{k: 0 for k in moves["categories"]}, "reached": 1, "success": 1}
    assert moves["counts"]["error"]["not_reached"] == 1
    assert sum(sum(row.values()) for row in moves["counts"].values()) == 8
    from vla_bench.compare import to_markdown as cmp_md

    md = cmp_md(c)
    assert "Where outcomes moved" in md and "Object not reached" in md
    same = transitions([(x, x) for x in runs[0].results], _layout(runs[0]))
    assert same["counts"]["success"]["success"] == 2
    assert [outcome_of(r) for r in runs[0].results] == A


def _layout(run):
    from vla_bench.report import layout_of

    return layout_of(run)


def test_html_report_has_stacked_bars_and_episode_links(tmp_path):
    from vla_bench.html_report import HtmlOptions, write_html

    results = _results(["not_reached"] * 4 + ["reached", "success", "error"])
    for r in results:
        r.video = str(tmp_path / "A" / "videos" / f"{r.episode_id}.mp4")
    ra = fake_run(tmp_path / "A", "libero", "libero_object", "pa", results, fingerprint="f")
    for r in results:
        (tmp_path / "A" / "videos").mkdir(exist_ok=True)
        open(r.video, "wb").write(b"\0")
    path, _ = write_html(load_runs([ra]), tmp_path / "out" / "report.html", HtmlOptions(budget_mb=1))
    html = path.read_text()
    assert 'class="outcomes"' in html and "Why episodes failed" in html
    # a link per failed episode with a video, at most k = 3 per category: 3 not reached, 1 reached, 1 error
    assert html.count('class="outcome-link"') == 5 and "t1_e03.mp4" not in html.split("olinks")[1]
    assert "t0_e00.mp4" in html and "../A/videos/" in html
    doc = json.loads(html.split('<script type="application/json" id="report-data">')[1].split("</script>")[0])
    assert "libero_outcomes" in doc["tables"]
