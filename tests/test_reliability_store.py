"""Run files that are damaged, resumed with other selections or labels (issue #13 items 5, 6, 10)."""
import base64
import collections
import json
import random
import shutil

import pytest

from vla_bench.cli import main
from vla_bench.report import build_tables, load_runs, to_markdown
from vla_bench.runner import EvalConfig, evaluate, prepare
from vla_bench.store import QUARANTINE, RunStore, load_run, read_results
from vla_bench.types import EpisodeResult, VlaBenchError

from conftest import EXPERT, TOY


def run(results_dir, **kw):
    args = dict(suite=TOY, policy=EXPERT, results_dir=str(results_dir), run_name="r", progress=False, workers=0)
    args.update(kw)
    return evaluate(EvalConfig(**args))


def manifest_of(run_dir):
    return json.loads((run_dir / "manifest.json").read_text())


def notes_of(run_dir):
    return [n for t in build_tables(load_runs([run_dir])) for n in t.notes]


# --- item 5: selections and labels on resume -----------------------------------------------------------

def test_resume_with_other_selection_is_recorded_and_reported(results_dir):
    d = run(results_dir, episodes=15)
    run(results_dir, episodes_per_task=2)
    run(results_dir, tasks=["up"], episodes=2)
    m = manifest_of(d)
    sels = m["selections"]
    assert [(s["session"], s["episodes"], s["episodes_per_task"], s["tasks"]) for s in sels] == [
        (1, 15, None, None), (2, None, 2, None), (3, 2, None, ["up"])]
    assert len(m["sessions"]) == 3
    ids = {r.episode_id for r in read_results(d / "episodes.jsonl")}
    assert m["episodes_requested"] == len(ids) > 15  # the union of the selections, all of it run
    note = [n for n in notes_of(d) if "covers" in n]
    assert note and f"covers {len(ids)} episodes" in note[0] and "--episodes 15 (session 1)" in note[0]
    assert "--episodes-per-task 2 (session 2)" in note[0] and "--episodes 2 --task up (session 3)" in note[0]
    assert not any("incomplete" in n for n in notes_of(d))


def test_resume_with_the_same_selection_adds_no_note(results_dir):
    d = run(results_dir, episodes=4)
    run(results_dir, episodes=4)
    m = manifest_of(d)
    assert [s["session"] for s in m["selections"]] == [1, 2] and m["episodes_requested"] == 4
    assert not any("covers" in n for n in notes_of(d))


def test_changed_label_is_refused_and_the_same_label_resumes(results_dir):
    d = run(results_dir, episodes=2, label="mine")
    with pytest.raises(VlaBenchError, match="made with --label 'mine'"):
        run(results_dir, episodes=3, label="other")
    run(results_dir, episodes=3)  # no --label: the run keeps its label
    run(results_dir, episodes=3, label="mine")
    assert manifest_of(d)["label"] == "mine"
    run(results_dir, run_name="nolabel", episodes=2)
    with pytest.raises(VlaBenchError, match="no --label"):
        run(results_dir, run_name="nolabel", episodes=2, label="late")


# --- item 10: udvla without a checkpoint --------------------------------------------------------------

def test_udvla_without_checkpoint_is_labelled_random_tiny(results_dir, capsys):
    _, _, episodes, _, manifest, run_dir = prepare(EvalConfig(suite=TOY, policy="udvla", results_dir=str(results_dir)))
    assert manifest.label == "udvla-random-tiny"
    assert "tiny random model" in capsys.readouterr().err
    store = RunStore.open(run_dir, manifest)
    store.append(EpisodeResult(episodes[0].episode_id, 0, episodes[0].task, False))
    store.close()
    tables = build_tables(load_runs([run_dir]))
    assert list(tables[0].frame["Method"]) == ["udvla-random-tiny"]
    assert any("not the paper's UD-VLA" in n for n in tables[0].notes)
    # resuming the same command keeps the automatic label; a checkpoint is the real model
    assert prepare(EvalConfig(suite=TOY, policy="udvla", policy_options={"checkpoint": "/x"},
                              results_dir=str(results_dir)))[4].label is None
    _, _, _, _, again, _ = prepare(EvalConfig(suite=TOY, policy="udvla", results_dir=str(results_dir)))
    RunStore.open(run_dir, again).close()
    assert manifest_of(run_dir)["label"] == "udvla-random-tiny"


# --- item 6: damaged files ----------------------------------------------------------------------------

BASE = ["eval", "--suite", TOY, "--policy", EXPERT, "--workers", "0", "--run-name", "r", "--no-progress",
        "--no-report", "--episodes", "6"]


@pytest.mark.parametrize("content", [b"", b"{\"suite\": \"toy\", \"spl", b"[]", b"null", b"\x00\x00\x00",
                                     b'{"suite": "toy", "split": "main", "policy": "p", "sessions": "x"}',
                                     b'{"suite": 3, "split": "main", "policy": "p"}'])
def test_damaged_manifest_is_a_clear_error(results_dir, capsys, content):
    assert main(BASE + ["--results-dir", str(results_dir)]) == 0
    (results_dir / "r" / "manifest.json").write_bytes(content)
    capsys.readouterr()
    for argv in (["report", str(results_dir / "r")], BASE + ["--results-dir", str(results_dir)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "manifest.json is damaged" in err and "Traceback" not in err, err
    assert len(read_results(results_dir / "r" / "episodes.jsonl")) == 6  # nothing lost


@pytest.mark.parametrize("junk, reason", [
    (b"\x00" * 40, "NUL bytes"), (b"ab", "not JSON"), (b"\xff\xfe{}", "not UTF-8"), (b"[]", "a JSON list"),
    (b"null", "a JSON null"), (b'{"episode_id": "ep004", "index": "4", "task": "up", "success": true}', "'index'"),
    (b'{"episode_id": "ep004", "index": 4, "task": "up", "success": "yes"}', "'success'"),
    (b'{"episode_id": "ep004", "index": 4, "task": "up", "success": true, "subtasks": [3]}', "subtasks[0]"),
])
def test_damaged_line_named_by_report_quarantined_and_rerun_on_resume(results_dir, capsys, junk, reason):
    assert main(BASE + ["--results-dir", str(results_dir)]) == 0
    path = results_dir / "r" / "episodes.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    damaged = lines[:4] + [junk + b"\n"] + lines[5:]  # line 5 (episode ep004) replaced
    path.write_bytes(b"".join(damaged))
    capsys.readouterr()
    assert main(["report", str(results_dir / "r")]) == 2
    err = capsys.readouterr().err
    assert f"episodes.jsonl line 5: " in err and reason in err and "Traceback" not in err, err
    assert main(BASE + ["--results-dir", str(results_dir)]) == 0
    err = capsys.readouterr().err
    assert "line 5" in err and QUARANTINE in err
    kept = path.read_bytes().splitlines(keepends=True)
    assert kept[:5] == lines[:4] + lines[5:6] and len(kept) == 6  # valid lines byte for byte, ep004 rerun
    assert sorted(r.episode_id for r in read_results(path)) == [f"ep00{i}" for i in range(6)]
    (q,) = [json.loads(x) for x in (results_dir / "r" / QUARANTINE).read_text().splitlines()]
    assert q["line"] == 5 and reason.strip("'") in q["reason"] and base64.b64decode(q["raw_base64"]) == junk
    assert main(["report", str(results_dir / "r")]) == 0


def _corrupt(rng: random.Random, data: bytes) -> bytes:
    kind = rng.choice(["flip", "flip", "truncate", "junk", "junk", "delete", "dup", "newline"])
    b = bytearray(data)
    if kind == "flip":
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == "truncate":
        del b[rng.randrange(len(b)):]
    elif kind == "delete":
        del b[rng.randrange(len(b))]
    elif kind == "newline":
        b[rng.randrange(len(b))] = 10
    else:
        lines = bytes(b).splitlines(keepends=True)
        at = rng.randrange(len(lines) + 1)
        if kind == "dup" and lines:
            extra = lines[rng.randrange(len(lines))]
        else:
            extra = rng.choice([b"\x00" * rng.randint(1, 64), b"ab", b"[]", b"null", b"{}", b"\xff\xfe\x00",
                                b'{"episode_id": "ep001"}', b'{"episode_id": 1, "index": 1, "task": "up", "success": 1}',
                                b"[" * 100000, bytes(rng.randrange(256) for _ in range(rng.randint(1, 80))),
                                b'{"episode_id": "ep002", "index": 2, "task": "up", "success": true, "steps": -1}',
                                b'{"episode_id": "ep002", "index": 2, "task": "up", "success": true, "wall_time": NaN}'])
            extra += b"\n"
        lines.insert(at, extra)
        b = bytearray(b"".join(lines))
    return bytes(b)


def test_fuzz_damaged_run_files_never_traceback_and_keep_every_valid_line(tmp_path):
    """200 seeded corruptions (byte flips, truncations, junk/duplicate lines, cut or added newlines) of the
    episodes log or the manifest: report and resume give a VlaBenchError or work, never another exception;
    every complete line is kept or quarantined, never dropped; a resumed run has every episode."""
    clean = run(tmp_path / "base", episodes=8)
    rng = random.Random(20260513)
    outcomes = collections.Counter()
    for case in range(200):
        d = tmp_path / "cases" / str(case)
        shutil.copytree(clean, d)
        target = d / ("manifest.json" if case % 5 == 0 else "episodes.jsonl")
        damaged = _corrupt(rng, target.read_bytes())
        target.write_bytes(damaged)
        try:
            load_runs([d])
            outcomes["report ok"] += 1
        except VlaBenchError:
            outcomes["report refused"] += 1
        try:
            evaluate(EvalConfig(suite=TOY, policy=EXPERT, results_dir=str(d.parent), run_name=d.name,
                                progress=False, workers=0, episodes=8))
        except VlaBenchError as exc:
            assert target.name == "manifest.json", f"case {case}: {exc}"
            outcomes["resume refused"] += 1
            continue
        outcomes["resumed"] += 1
        if target.name != "episodes.jsonl":
            continue
        complete = damaged.split(b"\n")[:-1]
        after = collections.Counter(d.joinpath("episodes.jsonl").read_bytes().split(b"\n")[:-1])
        q = d / QUARANTINE
        quarantined = collections.Counter(base64.b64decode(json.loads(x)["raw_base64"])
                                          for x in (q.read_text().splitlines() if q.exists() else []))
        for line, n in collections.Counter(complete).items():
            assert after[line] + quarantined[line] >= n, f"case {case}: line lost: {line[:60]!r}"
        ids = {r.episode_id for r in read_results(d / "episodes.jsonl")}
        assert {f"ep{i:03d}" for i in range(8)} <= ids, f"case {case}"
        _, results = load_run(d)
        to_markdown(build_tables(load_runs([d])))
    print(dict(outcomes))
    assert outcomes["resumed"] >= 150 and outcomes["report refused"] >= 50, outcomes
