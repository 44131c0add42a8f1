"""Clear one-paragraph errors instead of tracebacks (issue #13 item 9): exit status 2, the cause, a hint."""
import sys

import pytest

from vla_bench.cli import main

from conftest import EXPERT, TOY

EVAL = ["eval", "--suite", TOY, "--workers", "0", "--no-progress", "--no-report"]


def err_of(capsys, argv, code=2):
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err


@pytest.mark.parametrize("source, words", [
    ("import os\ndef act(:\n    pass\n", ["SyntaxError", "line 2", "def act(:"]),
    ("import os\nfrom os import no_such_name\n", ["ImportError", "no_such_name", "line 2"]),
    ("import no_such_package_xyz\n", ["No module named 'no_such_package_xyz'", "line 1"]),
    ("X = 1\nraise RuntimeError('broken at import')\n", ["RuntimeError: broken at import", "line 2"]),
])
def test_policy_module_that_fails_to_import(tmp_path, monkeypatch, capsys, source, words, request):
    name = f"usermod_{request.node.callspec.id.replace('-', '_')}".replace("[", "_").replace("]", "")
    name = "".join(c if c.isalnum() else "_" for c in name)
    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path / "res"), "--policy", f"{name}:Policy"])
    assert f"importing module {name!r} failed" in err and f"{name}.py" in err
    assert f"python -c 'import {name}'" in err  # the hint
    for w in words:
        assert w in err, err
    assert err.count("\n") <= 6
    sys.modules.pop(name, None)


def test_policy_module_that_does_not_exist(tmp_path, capsys):
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--policy", "no_such_user_module:P"])
    assert "no module named 'no_such_user_module'" in err and "PYTHONPATH" in err


def test_unknown_policy_message_is_plural(tmp_path, capsys):
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--policy", "nosuch"])
    assert "known policies:" in err and "policys" not in err


def test_results_dir_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    err = err_of(capsys, EVAL + ["--results-dir", str(f), "--policy", EXPERT])
    assert f"{f} (a folder on the way to the run directory) is a file" in err and "--results-dir" in err
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--run-name", "afile", "--policy", EXPERT])
    assert "is a file, not a folder" in err


def test_report_paths(tmp_path, capsys):
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--policy", EXPERT, "--episodes", "2"]) == 0
    f = tmp_path / "afile"
    f.write_text("x")
    err = err_of(capsys, ["report", str(tmp_path / "r"), "--out", str(f)])
    assert "is a file, not a folder; pass --out FOLDER" in err
    err = err_of(capsys, ["report", str(tmp_path / "missing")])
    assert "does not exist" in err and "no manifest.json" not in err
    err = err_of(capsys, ["report", str(f)])
    assert "is a file, not a run directory" in err
    (tmp_path / "empty").mkdir()
    assert "no manifest.json" in err_of(capsys, ["report", str(tmp_path / "empty")])


def test_episodes_above_the_split_are_noted(tmp_path, capsys):
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--policy", EXPERT, "--episodes", str(10**22)], 0)
    assert f"--episodes {10**22}: the split has 20 episodes; evaluating all 20" in err
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--run-name", "t", "--policy", EXPERT,
                                 "--task", "up", "--episodes", "999"], 0)
    assert "the selected tasks have" in err
    err = err_of(capsys, EVAL + ["--results-dir", str(tmp_path), "--run-name", "s", "--policy", EXPERT,
                                 "--episodes", "3"], 0)
    assert "note" not in err
