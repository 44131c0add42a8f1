"""report.json (docs/report-json.md, schema 2): written by `vla-bench report`, loaded back and checked key by key."""
import json
import math

import pytest

from fake_runs import calvin_run, libero_runs, simpler_run
from vla_bench.cli import main
from vla_bench.metrics import wilson
from vla_bench.report import RESERVED_KEYS, SCHEMA_VERSION, build_tables, load_runs, to_json
from vla_bench.types import VlaBenchError

RUN_KEYS = {"path": str, "name": str, "suite": str, "split": str, "label": str, "policy": str,
            "protocol_fingerprint": (str, type(None)), "protocol_version": (str, type(None)), "deviations": list,
            "warnings": list, "episodes": int, "episodes_requested": (int, type(None)), "successes": int,
            "errors": int, "error_reasons": dict, "videos": int, "harness_version": (str, type(None)),
            "git_commit": (str, type(None)), "early_stop": (dict, type(None))}
TABLE_KEYS = {"title", "suite", "kind", "columns", "rows", "data", "notes"}
CELL_KEYS = {"text", "value", "lo", "hi", "n", "successes", "interval", "published"}
NUM = (int, float, type(None))


def load_report(tmp_path, runs, capsys, *extra):
    out = tmp_path / "out"
    assert main(["report", *map(str, runs), "--out", str(out), *extra]) == 0
    capsys.readouterr()
    doc = json.loads((out / "report.json").read_text())  # strict JSON: no NaN tokens (json.loads accepts them...)
    assert "NaN" not in (out / "report.json").read_text() and "Infinity" not in (out / "report.json").read_text()
    return doc


def check_schema(doc):
    """Every key docs/report-json.md documents, with its type."""
    assert doc["schema_version"] == SCHEMA_VERSION == 2
    assert isinstance(doc["harness_version"], str)
    for run in doc["runs"]:
        assert set(run) == set(RUN_KEYS)
        for k, t in RUN_KEYS.items():
            assert isinstance(run[k], t), (k, run[k])
        assert all(isinstance(v, int) for v in run["error_reasons"].values())
    assert set(doc) == set(RESERVED_KEYS) | set(doc["tables"])
    for name in doc["tables"]:
        t = doc[name]
        assert set(t) == TABLE_KEYS
        assert t["kind"] in ("summary", "per_task", "per_subtask", "outcomes")
        assert len(t["rows"]) == len(t["data"])
        for row, drow in zip(t["rows"], t["data"]):
            assert list(row) == t["columns"]
            assert isinstance(drow["published"], bool) and isinstance(drow["Method"], str)
            for key, cell in drow.items():
                if not isinstance(cell, dict):
                    continue
                assert CELL_KEYS <= set(cell) <= CELL_KEYS | {"of", "count", "outcome"}, cell
                assert all(isinstance(cell[k], NUM) for k in ("value", "lo", "hi", "n", "successes"))
                assert cell["interval"] in ("wilson95", "normal95", None)
                assert cell["published"] == drow["published"]
                if key in row:
                    assert cell["text"] == str(row[key]) or (row[key] in ("", None) and cell["value"] is None)
                if cell["interval"] == "wilson95":
                    k, n = cell["successes"], cell["n"]
                    assert cell["value"] == pytest.approx(k / n)
                    assert (cell["lo"], cell["hi"]) == pytest.approx(wilson(k, n))
                if cell["interval"]:
                    assert cell["lo"] <= cell["value"] <= cell["hi"]


def test_calvin_report_json_round_trip(tmp_path, capsys):
    run = calvin_run(tmp_path / "c", n=30, error_every=10, videos=False, deviations=("TinyRenderer images",))
    doc = load_report(tmp_path, [run], capsys, "--reference")
    check_schema(doc)
    assert doc["tables"] == ["calvin", "calvin_per_subtask", "calvin_outcomes"]
    info = doc["runs"][0]
    assert info["protocol_fingerprint"] == "fp1" and info["deviations"] == ["TinyRenderer images"]
    assert info["episodes"] == 30 and info["errors"] == 3
    assert info["error_reasons"] == {"RuntimeError: simulator crashed": 3}
    t = doc["calvin"]
    assert t["suite"] == "calvin" and t["kind"] == "summary"
    ours = t["data"][0]
    assert not ours["published"] and ours["split"] == "ABC_D"
    run_results = load_runs([run])[0].results
    first = sum(e.subtasks_completed >= 1 for e in run_results)
    assert ours["1"]["successes"] == first and ours["1"]["n"] == 30
    avg = ours["Avg. Len."]
    assert avg["interval"] == "normal95" and avg["successes"] is None
    assert avg["value"] == pytest.approx(sum(min(e.subtasks_completed, 5) for e in run_results) / 30)
    assert ours["N"]["value"] == 30
    paper = [d for d in t["data"] if d["published"]]
    udvla = next(d for d in paper if d["Method"] == "UD-VLA")
    assert udvla["Avg. Len."]["value"] == 4.64 and udvla["Avg. Len."]["lo"] is None and udvla["split"] == "ABCD_D"
    assert any("deviations" in n for n in t["notes"]) and any("error" in n for n in t["notes"])
    per = doc["calvin_per_subtask"]
    assert per["kind"] == "per_subtask"
    assert all(d["Success"]["interval"] == "wilson95" for d in per["data"])
    out = doc["calvin_outcomes"]
    assert out["kind"] == "outcomes" and info["early_stop"] is None
    every = out["data"][0]
    assert every["Failed subtask"] == "all" and every["N"]["value"] == 30
    assert every["Success"]["count"] == sum(e.success and e.error is None for e in run_results)
    assert every["Error"]["count"] == 3 and every["Error"]["outcome"] == "error"


def test_libero_and_simpler_json(tmp_path, capsys):
    runs = libero_runs(tmp_path) + [simpler_run(tmp_path / "s")]
    doc = load_report(tmp_path, runs, capsys, "--reference")
    check_schema(doc)
    assert doc["tables"] == ["libero", "libero_per_task", "libero_outcomes", "simpler", "simpler_grasp", "simpler_outcomes"]
    assert {r["suite"] for r in doc["runs"]} == {"libero", "simpler"}
    lib = doc["libero"]["data"][0]
    assert lib["Spatial"]["value"] == pytest.approx(0.8)
    assert lib["Average"]["of"] == ["Spatial", "Object", "Goal", "Long"]
    four = [lib[c]["value"] for c in ("Spatial", "Object", "Goal", "Long")]
    assert lib["Average"]["interval"] is None and math.isclose(lib["Average"]["value"], sum(four) / 4)
    grasp = doc["simpler_grasp"]["data"][0]
    assert grasp["Overall"]["successes"] == sum(
        e.metrics["grasped"] for e in load_runs([runs[-1]])[0].results)
    assert any("stand-in" in n for n in doc["simpler"]["notes"])


def test_empty_cells_are_null_not_nan(tmp_path):
    runs = load_runs(libero_runs(tmp_path)[:1])
    doc = json.loads(to_json(build_tables(runs), runs))
    row = doc["libero"]["data"][0]
    assert row["Object"]["value"] is None and row["Object"]["text"] == "–"
    assert row["Average"]["value"] is None  # a mean of missing suites is empty


def test_reserved_table_names_are_refused(tmp_path):
    runs = load_runs(libero_runs(tmp_path)[:1])
    tables = build_tables(runs)
    tables[0].name = "runs"
    with pytest.raises(VlaBenchError, match="reserved"):
        to_json(tables, runs)
