"""`vla-bench compare`: paired statistics over shared episodes, refusals, md/json/html output."""
import json
import math

import numpy as np
import pytest
from scipy.stats import binomtest

from fake_runs import calvin_results, fake_run, libero_runs
from vla_bench import compare
from vla_bench.cli import main
from vla_bench.types import EpisodeResult


def binary_run(root, outcomes, tasks=None, **kw):
    tasks = tasks or ["t"]
    res = [EpisodeResult(f"e{i:03d}", i, tasks[i % len(tasks)], bool(s)) for i, s in enumerate(outcomes)]
    return fake_run(root, "libero", "libero_goal", kw.pop("policy", "p"), res, fingerprint=kw.pop("fingerprint", "fp"),
                    **kw)


def test_mcnemar_is_the_exact_binomial_test_on_discordant_pairs():
    assert compare.mcnemar_exact(2, 9) == pytest.approx(binomtest(9, 11, 0.5).pvalue)
    assert compare.mcnemar_exact(0, 0) == 1.0
    assert compare.mcnemar_exact(0, 6) == pytest.approx(2 * 0.5 ** 6)


def test_newcombe_interval_properties():
    lo, hi = compare.newcombe_paired(20, 3, 10, 17)
    d = (10 - 3) / 50
    assert lo < d < hi and -1 <= lo and hi <= 1
    assert compare.newcombe_paired(20, 10, 3, 17) == pytest.approx((-hi, -lo))  # swapping A and B mirrors it
    # more discordance, same difference: wider
    lo2, hi2 = compare.newcombe_paired(15, 8, 15, 12)
    assert hi2 - lo2 > hi - lo
    # identical runs: centred on 0
    lo3, hi3 = compare.newcombe_paired(30, 0, 0, 20)
    assert lo3 == pytest.approx(-hi3) and lo3 < 0 < hi3
    # the interval covers the true difference about 95% of the time (coarse Monte Carlo check)
    rng = np.random.default_rng(1)
    p = np.array([0.4, 0.15, 0.25, 0.2])  # both, a_only, b_only, neither; true diff 0.10
    hits = sum(lo <= 0.10 <= hi for lo, hi in (compare.newcombe_paired(*rng.multinomial(80, p)) for _ in range(400)))
    assert 0.90 <= hits / 400 <= 0.99


def test_paired_bootstrap_and_t_are_deterministic_and_agree():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 6, 200).astype(float)
    y = np.clip(x + rng.integers(-1, 3, 200), 0, 5)
    a = compare.paired_bootstrap(x, y)
    assert a == compare.paired_bootstrap(x, y)
    mean, (lo, hi), p = compare.paired_t(x, y)
    assert lo < mean < hi and a[0] < mean < a[1] and p < 0.05
    assert abs((a[1] - a[0]) - (hi - lo)) < 0.25 * (hi - lo)


def test_compare_success_over_shared_episodes_only(tmp_path):
    a_out = [1] * 30 + [0] * 30 + [1] * 10
    b_out = [1] * 30 + [1] * 12 + [0] * 18  # 60 episodes: 12 B-only successes, 0 A-only
    a = binary_run(tmp_path / "a", a_out, tasks=["t1", "t2"])
    b = binary_run(tmp_path / "b", b_out, tasks=["t1", "t2"], policy="q")
    c = compare.compare_paths(a, b)
    s = c.success
    assert s["n"] == 60 and c.only_a == 10 and c.only_b == 0
    assert (s["both"], s["a_only"], s["b_only"], s["neither"]) == (30, 0, 12, 18)
    assert s["diff"] == pytest.approx(12 / 60) and s["p_value"] == pytest.approx(2 * 0.5 ** 12)
    assert 0 < s["ci"][0] < s["diff"] < s["ci"][1]
    assert c.chain is None  # LIBERO has no chains
    assert [t["task"] for t in c.per_task] == ["t1", "t2"] and sum(t["n"] for t in c.per_task) == 60
    md = compare.to_markdown(c)
    assert "+20.0 pts" in md and "McNemar exact" in md and "10 only in A" in md


def test_compare_calvin_average_length(tmp_path):
    base = calvin_results(120, seed=0)
    better = [EpisodeResult(**{**r.to_dict(), "subtasks": r.subtasks}) for r in base]
    for r in better[::3]:
        r.subtasks_completed = min(5, r.subtasks_completed + 1)
        r.success = r.subtasks_completed == 5
    a = fake_run(tmp_path / "a", "calvin", "ABC_D", "old", base)
    b = fake_run(tmp_path / "b", "calvin", "ABC_D", "new", better)
    c = compare.compare_paths(a, b)
    ch = c.chain
    expected = sum(y.subtasks_completed - x.subtasks_completed for x, y in zip(base, better)) / 120
    assert ch["chain_length"] == 5 and ch["diff"] == pytest.approx(expected) and ch["diff"] > 0
    assert ch["ci"][0] < ch["diff"] < ch["ci"][1] and ch["bootstrap_ci"][0] <= ch["diff"] <= ch["bootstrap_ci"][1]
    assert ch["p_value"] < 0.001 and ch["ci"][0] > 0
    doc = json.loads(compare.to_json(c))
    assert doc["schema_version"] == 1 and doc["kind"] == "compare" and doc["chain"]["test"] == "paired-t"
    assert doc["a"]["protocol_fingerprint"] == doc["b"]["protocol_fingerprint"] == doc["protocol_fingerprint"]
    assert doc["success"]["test"] == "mcnemar-exact" and doc["bootstrap"] == {"seed": 0, "resamples": 10000}
    assert doc["episodes_compared"] == 120 and math.isclose(doc["chain"]["b"] - doc["chain"]["a"], ch["diff"])


def test_compare_cut_chains_are_out_of_the_recorded_chain_length(tmp_path):
    """A run whose protocol cuts every chain (CALVIN chain_length=k) compares Avg. Len. out of k, not out of 5."""
    rng = np.random.default_rng(4)
    runs = []
    for name, p in (("a", 0.5), ("b", 0.8)):
        res = []
        for i in range(40):
            done = next((j for j in range(3) if rng.random() > p), 3)
            res.append(EpisodeResult(f"seq{i:04d}", i, "t", done == 3, subtasks_completed=done))
        runs.append(fake_run(tmp_path / name, "calvin", "D_D", name, res, constants={"chain_length": 3},
                             deviations=("chain_length=3",)))
    c = compare.compare_paths(*runs)
    assert c.chain_length == 3 and c.chain["chain_length"] == 3
    md = compare.to_markdown(c)
    assert "Avg. Len. (0–3)" in md and "(0–5)" not in md
    one = [fake_run(tmp_path / f"one{n}", "calvin", "D_D", n, [EpisodeResult("seq0", 0, "t", s, subtasks_completed=int(s))],
                    constants={"chain_length": 1}) for n, s in (("x", True), ("y", False))]
    c1 = compare.compare_paths(*one)
    assert c1.chain_length == 1 and c1.chain is None  # one subtask: Avg. Len. is the success rate


def test_refuses_different_protocols_and_disjoint_runs(tmp_path, capsys):
    a = binary_run(tmp_path / "a", [1, 0, 1], deviations=("image_size=128",))
    b = binary_run(tmp_path / "b", [1, 1, 1], fingerprint="other")
    assert main(["compare", str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert "different protocols" in err and "fp" in err and "other" in err and "image_size=128" in err
    c = fake_run(tmp_path / "c", "libero", "libero_goal", "p", [EpisodeResult("zzz", 0, "t", True)], fingerprint="fp")
    assert main(["compare", str(a), str(c)]) == 2
    assert "share no finished episode" in capsys.readouterr().err
    d = libero_runs(tmp_path / "l")[0]
    e = fake_run(tmp_path / "e", "calvin", "ABC_D", "p", calvin_results(3), fingerprint="libero_spatial")
    assert main(["compare", str(d), str(e)]) == 2
    assert "different suites" in capsys.readouterr().err


def test_cli_formats(tmp_path, capsys):
    a = fake_run(tmp_path / "a", "calvin", "ABC_D", "old", calvin_results(20, seed=0))
    b = fake_run(tmp_path / "b", "calvin", "ABC_D", "new", calvin_results(20, seed=1))
    assert main(["compare", str(a), str(b), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes_compared"] == 20
    out = tmp_path / "cmp"
    assert main(["compare", str(a), str(b), "--format", "html", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "compare.html")
    doc = (out / "compare.html").read_text()
    assert "B: new vs A: old" in doc and "data:image/svg+xml;base64," in doc and 'id="report-data"' in doc
    assert (out / "compare.md").read_text().startswith("### Compare: B: new vs A: old")


def test_compare_names_every_setting_the_two_policies_differ_in(tmp_path):
    """Two real toy runs of one policy under different settings: the note and compare.json name exactly the
    settings that differ (an arm should differ only in what is compared); different policies get no such note."""
    from vla_bench.runner import EvalConfig, evaluate

    def run(name, policy="vla_bench.testing:ToyExpert", **opts):
        evaluate(EvalConfig(suite="vla_bench.testing:ToySuite", policy=policy, policy_options=opts, episodes=4,
                            workers=0, run_name=name, results_dir=str(tmp_path), progress=False))
        return tmp_path / name

    a, b = run("a", chunk=1), run("b", chunk=2, fail_every=2)
    c = compare.compare_paths(a, b)
    diff = compare.policy_differences(c.a, c.b)
    assert sorted(d.split(":")[0] for d in diff) == ["chunk", "fail_every"], diff
    assert "chunk: A 1, B 2" in diff
    note = next(n for n in compare.notes(c) if n.startswith("The policies differ"))
    assert "2 setting(s)" in note and "fail_every" in note
    assert json.loads(compare.to_json(c))["policy_differences"] == diff
    same = compare.compare_paths(a, run("a2", chunk=1))
    assert compare.policy_differences(same.a, same.b) == []
    assert not any(n.startswith("The policies differ") for n in compare.notes(same))
