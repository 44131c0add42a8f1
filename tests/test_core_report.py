import json

import pytest

from vla_bench.cli import main
from vla_bench.report import build_tables, load_runs, to_markdown
from vla_bench.store import RunStore
from vla_bench.types import EpisodeResult, SubtaskResult, VlaBenchError


def fake_run(root, suite, split, policy, results, fingerprint="fp1", deviations=()):
    store = RunStore.open(root, {"suite": suite, "split": split, "policy": policy, "suite_options": {},
                                 "policy_config": {}, "protocol_fingerprint": fingerprint,
                                 "deviations": list(deviations), "episodes_requested": len(results)})
    for r in results:
        store.append(r)
    store.close()
    return root


def chain(i, k):
    names = ["open_drawer", "lift_red_block_table", "place_in_drawer", "turn_on_led", "move_slider_left"]
    return EpisodeResult(f"seq{i:04d}", i, names[0], k == 5, subtasks_completed=k,
                         subtasks=[SubtaskResult(n, j < k, 30) for j, n in enumerate(names[: k + 1])])


def test_calvin_table_has_paper_layout_and_reference_rows(tmp_path, capsys):
    run = fake_run(tmp_path / "c", "calvin", "ABC_D", "expert", [chain(i, k) for i, k in enumerate([5, 5, 3, 0])],
                   deviations=("TinyRenderer images instead of EGL",))
    tables = build_tables(load_runs([run]), reference=True)
    t = tables[0].frame
    assert list(t.columns) == ["Method", "Task", "1", "2", "3", "4", "5", "Avg. Len.", "N"]
    ours = t.iloc[0]
    assert ours["Task"] == "ABC→D" and ours["1"].startswith("0.750") and ours["Avg. Len."].startswith("3.25")
    assert any(m.startswith("UD-VLA") and "(paper)" in m for m in t["Method"])
    md = to_markdown(tables)
    assert "TinyRenderer images instead of EGL" in md
    assert main(["report", str(run), "--format", "json", "--out", str(tmp_path / "out")]) == 0
    data = json.loads(capsys.readouterr().out)
    per = {r["Subtask"]: r for r in data["calvin_per_subtask"]["rows"]}
    assert per["open_drawer"]["Attempts"] == 4 and per["open_drawer"]["Successes"] == 3
    assert (tmp_path / "out" / "calvin.csv").exists() and (tmp_path / "out" / "report.md").exists()


def test_libero_columns_and_average(tmp_path):
    runs = []
    for split, k in [("libero_spatial", 9), ("libero_object", 8), ("libero_goal", 7), ("libero_10", 6)]:
        res = [EpisodeResult(f"t0_e{i}", i, "task0", i < k) for i in range(10)]
        runs.append(fake_run(tmp_path / split, "libero", split, "p", res, fingerprint=split))
    t = build_tables(load_runs(runs))[0].frame
    row = t.iloc[0]
    assert row["Spatial"].startswith("90.0%") and row["Long"].startswith("60.0%") and row["Average"] == "75.0%"


def test_shards_merge_but_different_protocols_are_refused(tmp_path):
    a = fake_run(tmp_path / "a", "calvin", "D_D", "p", [chain(0, 5)])
    b = fake_run(tmp_path / "b", "calvin", "D_D", "p", [chain(1, 1)])
    t = build_tables(load_runs([a, b]))[0].frame
    assert t.iloc[0]["N"] == 2
    c = fake_run(tmp_path / "c", "calvin", "D_D", "p", [chain(2, 1)], fingerprint="other")
    with pytest.raises(VlaBenchError, match="different protocols"):
        build_tables(load_runs([a, c]))


def test_report_of_non_run_dir_is_an_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "not a vla-bench run directory" in capsys.readouterr().err
