"""`vla-bench plan` and `eval --stop-when`: the planned designs checked by simulation, the confidence sequence's
coverage by simulation, and early stopping on real runs (the toy suite with 1 and 2 workers, and CALVIN)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from vla_bench.cli import main
from vla_bench.compare import mcnemar_exact
from vla_bench.metrics import wilson
from vla_bench.plan import mcnemar_power, plan_paired, plan_rate
from vla_bench.report import build_tables, load_runs, to_json, to_markdown
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.stopping import Rule, cs_path, cs_raw, parse_rule, simulate
from vla_bench.store import read_results
from vla_bench.types import EpisodeResult, VlaBenchError

from conftest import EXPERT, TOY
from fake_runs import fake_run

SIMS = 20_000


def _sim_halfwidth(p, n, rng):
    k = rng.binomial(n, p, SIMS)
    ks, counts = np.unique(k, return_counts=True)
    hw = np.array([(wilson(int(x), n)[1] - wilson(int(x), n)[0]) / 2 for x in ks])
    return float((hw * counts).sum() / SIMS)


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9, 0.97])
def test_plan_rate_agrees_with_simulation(p):
    """The planned n gives the target expected Wilson half-width in a simulation of that design (within 5%),
    and n ± 5% misses / over-meets the target: the simulated n is within 5% of the plan's."""
    w = 0.05
    plan = plan_rate(p, w)
    rng = np.random.default_rng(1)
    sim = _sim_halfwidth(p, plan.episodes, rng)
    lo_n, hi_n = int(plan.episodes * 0.95), int(np.ceil(plan.episodes * 1.05))
    sim_lo, sim_hi = _sim_halfwidth(p, lo_n, rng), _sim_halfwidth(p, hi_n, rng)
    print(f"\nplan rate p={p} w={w}: n={plan.episodes}, planned E[hw]={plan.expected_halfwidth:.4f}, simulated "
          f"{sim:.4f}; simulated at {lo_n}: {sim_lo:.4f}, at {hi_n}: {sim_hi:.4f}")
    assert abs(sim - plan.expected_halfwidth) <= 0.05 * plan.expected_halfwidth
    assert sim <= w * 1.01 and sim_lo > w and sim_hi < w


def _sim_power(n, p01, p10, rng, sims=10_000, alpha=0.05):
    """Simulated studies of n pairs, each tested with compare.mcnemar_exact (the test `compare` reports)."""
    counts = rng.multinomial(n, [p10, p01, 1 - p01 - p10], size=sims)
    cache = {}
    rejected = 0
    for a_only, b_only, _ in counts:
        key = (int(a_only), int(b_only))
        if key not in cache:
            cache[key] = mcnemar_exact(*key) <= alpha
        rejected += cache[key]
    return rejected / sims


@pytest.mark.parametrize("design", [dict(diff=0.1, discordance=0.2, p_a=0.6), dict(diff=-0.15, p_a=0.7),
                                    dict(diff=0.05, discordance=0.08, p_a=0.85)])
def test_plan_compare_agrees_with_simulation(design):
    """The planned pairs reach the target power in simulated studies tested with the exact McNemar test
    (within 5%), and 5% fewer pairs fall short, 5% more exceed it."""
    plan = plan_paired(power=0.8, **design)
    rng = np.random.default_rng(2)
    n = plan.episodes
    sim = _sim_power(n, plan.p01, plan.p10, rng)
    lo_n, hi_n = int(n * 0.95), int(np.ceil(n * 1.05))
    sim_lo, sim_hi = _sim_power(lo_n, plan.p01, plan.p10, rng), _sim_power(hi_n, plan.p01, plan.p10, rng)
    print(f"\nplan compare {design}: n={n}, planned power {plan.achieved_power:.4f}, simulated {sim:.4f}; "
          f"simulated at {lo_n}: {sim_lo:.4f}, at {hi_n}: {sim_hi:.4f}")
    assert abs(sim - plan.achieved_power) <= 0.05 * plan.achieved_power
    assert plan.achieved_power >= 0.8 and mcnemar_power(n - 1, plan.p01, plan.p10) < 0.8 + 0.01
    assert sim_lo < 0.8 < sim_hi


def test_mcnemar_power_uses_the_test_compare_reports():
    """The critical region in the power calculation is exactly where compare.mcnemar_exact rejects: with
    p01 = 1, p10 = 0 every pair is discordant for B, so the power at n is 1 iff b = n rejects."""
    for n in range(1, 12):
        assert mcnemar_power(n, 1.0, 0.0) == (1.0 if mcnemar_exact(0, n) <= 0.05 else 0.0)


def _pair_runs(tmp_path):
    """Two runs of the same 200 episodes: A succeeds on 120, B on the same 120 plus 30, minus 10."""
    a, b = [], []
    for i in range(200):
        sa = i < 120
        sb = (i < 120 and i >= 10) or 120 <= i < 150
        a.append(EpisodeResult(f"e{i:03d}", i, "t", sa, steps=10))
        b.append(EpisodeResult(f"e{i:03d}", i, "t", sb, steps=10))
    return fake_run(tmp_path / "A", "toy", "main", "pa", a), fake_run(tmp_path / "B", "toy", "main", "pb", b)


def test_plan_cli_uses_pilot_rates_and_discordance(tmp_path, capsys):
    ra, rb = _pair_runs(tmp_path)
    assert main(["plan", "compare", "--pilot", str(ra), str(rb), "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["pilot"]["discordance"] == pytest.approx(40 / 200) and doc["discordance"] == pytest.approx(0.2)
    assert doc["diff"] == pytest.approx(0.1) and doc["p_a"] == pytest.approx(0.6)
    assert doc["episodes"] == plan_paired(0.1, 0.2, 0.6).episodes
    # a different difference to detect, with the pilots' discordance
    assert main(["plan", "compare", "--pilot", str(ra), str(rb), "--diff", "0.15", "--format", "json"]) == 0
    doc2 = json.loads(capsys.readouterr().out)
    assert doc2["discordance"] == pytest.approx(0.2) and doc2["episodes"] < doc["episodes"]
    assert main(["plan", "rate", "--pilot", str(ra), "--halfwidth", "0.05", "--format", "json"]) == 0
    doc3 = json.loads(capsys.readouterr().out)
    assert doc3["p"] == pytest.approx(0.6) and doc3["episodes"] == plan_rate(0.6, 0.05).episodes
    assert main(["plan", "rate", "--p", "0.8", "--halfwidth", "0.03"]) == 0
    out = capsys.readouterr().out
    assert "Episodes needed: " in out and "--stop-when halfwidth<0.03" in out


@pytest.mark.parametrize("argv, msg", [
    (["plan", "rate"], "give either --p RATE or --pilot"),
    (["plan", "rate", "--p", "1.5"], "must be in [0, 1]"),
    (["plan", "compare", "--pa", "0.5", "--diff", "0.2", "--discordance", "0.1"], "must be at least |diff|"),
    (["plan", "compare", "--pa", "0.5"], "give --diff"),
    (["eval", "--suite", TOY, "--stop-when", "width<0.1"], "unknown rule"),
    (["eval", "--suite", TOY, "--stop-when", "above:2"], "must be in (0, 1)"),
])
def test_user_mistakes_are_one_line_errors(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------------ confidence sequence

def test_confidence_sequence_is_valid_and_contains_the_estimate():
    lo, hi = cs_raw([0, 3, 10, 50], [10, 10, 10, 100])
    assert lo[0] == 0 and hi[2] == 1 and (lo <= np.array([0, 0.3, 1, 0.5])).all()
    # wider than the fixed-n Wilson interval (the price of peeking), and shrinking with n
    w = wilson(50, 100)
    assert lo[3] < w[0] and hi[3] > w[1]
    lo2, hi2 = cs_raw([500], [1000])
    assert hi2[0] - lo2[0] < hi[3] - lo[3]
    # the running intersection never widens
    path_lo, path_hi = cs_path(np.random.default_rng(0).random(300) < 0.7)
    assert (np.diff(path_lo) >= 0).all() and (np.diff(path_hi) <= 0).all()


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_stopped_interval_keeps_95_percent_coverage(p):
    """2000 simulated runs at a known rate, each stopped when the interval's half-width is below 0.05: the
    interval at the stop covers p in ≥ 94.5% of runs; so does the whole sequence up to 2000 episodes."""
    sim = simulate(p, [parse_rule("halfwidth<0.05")], runs=2000, max_episodes=2000, seed=3)
    print(f"\ncoverage p={p} rule halfwidth<0.05: at stop {sim['coverage_at_stop']:.4f}, time-uniform "
          f"{sim['coverage_uniform']:.4f}, stopped {sim['stopped']:.3f}, episodes mean {sim['episodes_mean']:.0f} "
          f"quartiles {sim['episodes_quartiles']}")
    assert sim["coverage_at_stop"] >= 0.945 and sim["coverage_uniform"] >= 0.945
    assert sim["stopped"] == 1.0


@pytest.mark.parametrize("p, rule", [(0.8, "decided:0.8"), (0.75, "above:0.7"), (0.5, "below:0.5")])
def test_threshold_rules_keep_coverage(p, rule):
    sim = simulate(p, [parse_rule(rule)], runs=2000, max_episodes=1500, seed=4)
    print(f"\ncoverage p={p} rule {rule}: at stop {sim['coverage_at_stop']:.4f}, stopped {sim['stopped']:.3f}")
    assert sim["coverage_at_stop"] >= 0.945


def test_peeking_at_wilson_intervals_would_fail_the_same_check():
    """The same check applied to the fixed-n Wilson interval with the rule "stop once it excludes 0.5" at
    p = 0.5 (peeking after every episode) fails: the coverage check can fail."""
    rng = np.random.default_rng(5)
    covered = 0
    for _ in range(500):
        s = np.cumsum(rng.random(1000) < 0.5)
        for t in range(1, 1001):
            lo, hi = wilson(int(s[t - 1]), t)
            if lo > 0.5 or hi < 0.5 or t == 1000:
                covered += lo <= 0.5 <= hi
                break
    assert covered / 500 < 0.8


def test_rule_syntax():
    assert parse_rule("halfwidth<0.05") == Rule("halfwidth", 0.05)
    assert parse_rule(" above:0.8 ").text == "above:0.8"
    assert parse_rule("decided:0.5").holds(0.6, 0.7) and not parse_rule("decided:0.5").holds(0.4, 0.7)
    with pytest.raises(VlaBenchError):
        parse_rule("halfwidth<0.7")


# ------------------------------------------------------------------------------------------ eval --stop-when

def _run(results_dir, name, workers, rule, **kw):
    cfg = EvalConfig(suite=TOY, policy=EXPERT, results_dir=str(results_dir), run_name=name, progress=False,
                     workers=workers, suite_options={"num_episodes": 60}, policy_options={"fail_every": 4},
                     stop_when=(rule,) if rule else (), **kw)
    return evaluate(cfg)


def test_early_stop_counts_the_official_prefix_whatever_the_workers(results_dir):
    """With 1 and 2 workers the run stops at the same episode and counts the same episodes; the stop is a
    recorded deviation and the report prints the confidence-sequence interval."""
    rule = "above:0.4"
    one, two = _run(results_dir, "w1", 1, rule), _run(results_dir, "w2", 2, rule)
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (one, two))
    e1, e2 = m1["early_stop"], m2["early_stop"]
    assert e1["stopped"] and e1["covered"] < 60
    assert (e1["covered"], e1["episode_ids"], e1["interval"]) == (e2["covered"], e2["episode_ids"], e2["interval"])
    assert e1["episode_ids"] == [f"ep{i:03d}" for i in range(e1["covered"])]
    # the sequential answer: the prefix's CS lower end is above 0.4 now and was not one episode earlier
    outcomes = [i % 4 != 0 for i in range(e1["covered"])]
    lo, hi = cs_path(outcomes)
    assert lo[-1] > 0.4 >= lo[-2] and e1["interval"][0] == pytest.approx(lo[-1])
    assert any(d.startswith("early stop (--stop-when above:0.4): only the first") for d in m2["deviations"])
    # episodes the second worker finished after the stop are kept in the file but not counted
    assert len(read_results(two / "episodes.jsonl")) >= e2["covered"]
    runs = load_runs([two])
    assert len(runs[0].results) == e2["covered"]
    md = to_markdown(build_tables(runs))
    assert f"stopped early by --stop-when above:0.4 after {e2['covered']} of 60" in md
    assert f"[{100 * lo[-1]:.1f}, {100 * hi[-1]:.1f}]" in md and "incomplete" not in md
    doc = json.loads(to_json(build_tables(runs), runs))
    assert doc["runs"][0]["early_stop"]["lo"] == pytest.approx(lo[-1])
    # resuming with the same rule runs nothing more; without it, the run goes on and the deviation goes
    n_before = len(read_results(one / "episodes.jsonl"))
    _run(results_dir, "w1", 1, rule)
    assert len(read_results(one / "episodes.jsonl")) == n_before
    _run(results_dir, "w1", 1, None)
    m = json.loads((one / "manifest.json").read_text())
    assert "early_stop" not in m and not any(d.startswith("early stop") for d in m["deviations"])
    assert len(load_runs([one])[0].results) == 60


def test_rule_that_never_holds_runs_everything_and_reports_the_sequence(results_dir):
    run = _run(results_dir, "never", 1, "halfwidth<0.01")
    m = json.loads((run / "manifest.json").read_text())
    assert not m["early_stop"]["stopped"] and m["early_stop"]["covered"] == 60
    assert not any(d.startswith("early stop") for d in m["deviations"])
    md = to_markdown(build_tables(load_runs([run])))
    assert "the rule did not hold (60 episodes)" in md and "confidence sequence" in md


def test_calvin_expert_stops_early_on_chain_success(tmp_path):
    """A real CALVIN run: the rule watches the success of the whole chain of 5 subtasks."""
    out = subprocess.run([sys.executable, "-m", "vla_bench.cli", "eval", "--suite", "calvin", "--policy",
                          "calvin-expert", "--episodes", "12", "--workers", "1", "--stop-when", "above:0.2",
                          "--results-dir", str(tmp_path), "--run-name", "c", "--no-progress"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    m = json.loads((tmp_path / "c" / "manifest.json").read_text())
    rec = m["early_stop"]
    res = sorted(read_results(tmp_path / "c" / "episodes.jsonl"), key=lambda r: r.index)[: rec["covered"]]
    assert rec["stopped"] and rec["covered"] < 12
    assert rec["successes"] == sum(r.subtasks_completed == 5 for r in res) == sum(r.success for r in res)
    assert "stopped early by --stop-when above:0.2" in out.stdout
