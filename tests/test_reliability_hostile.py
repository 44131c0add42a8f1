"""Hostile conditions (issue #29): a full disk, read-only folders, run names that escape, secrets guessed from
names, bad numbers on the command line, wild actions, a policy that cannot be built, HTML in labels.

The full and read-only disks are real: small tmpfs mounts (root only; skipped where mount is not allowed).
"""
import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from vla_bench.cli import main
from vla_bench.fileio import OUTPUTS, WriteError, atomic_write
from vla_bench.runner import EvalConfig, evaluate
from vla_bench.store import read_manifest, scan_results
from vla_bench.testing import ToyExpert

from conftest import EXPERT, TOY

EVAL = ["eval", "--suite", TOY, "--policy", EXPERT, "--workers", "0", "--no-progress", "--no-report"]


def err_of(capsys, argv, code=2):
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err


def one_line_error(err: str) -> str:
    lines = [x for x in err.splitlines() if x.startswith("vla-bench: error:")]
    assert len(lines) == 1 and err.strip().count("\n") == 0, err
    return lines[0]


class Mount:
    """A tmpfs of ``kb`` KiB at a fresh folder: ``fill()`` leaves it full, ``readonly()`` remounts it read-only."""

    def __init__(self, base: Path, kb: int):
        self.path = base / f"mnt-{uuid.uuid4().hex[:6]}"
        self.path.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kb}k", "tmpfs", str(self.path)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): needs root")

    def fill(self) -> None:
        fd = os.open(self.path / f"filler-{uuid.uuid4().hex[:6]}", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 512)
        except OSError:
            pass
        finally:
            os.close(fd)
        assert shutil.disk_usage(self.path).free == 0

    def readonly(self) -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True)

    def umount(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def tmpfs(tmp_path):
    made = []

    def make(kb: int = 64) -> Mount:
        made.append(Mount(tmp_path, kb))
        return made[-1]

    yield make
    for m in made:
        m.umount()


def no_temp_files(folder: Path) -> list[str]:
    return [str(p) for p in folder.rglob("*") if p.name.endswith(".tmp") or ".tmp" in p.name]


def all_lines_whole(path: Path) -> int:
    scan = scan_results(path)
    assert not scan.bad and scan.torn == b"", (scan.bad, scan.torn[:80])
    return len(scan.records)


# ------------------------------------------------------------------------------------------ 1. full disk

@pytest.mark.parametrize("workers", ["0", "1"])
def test_disk_full_during_the_run_stops_in_one_line_and_tears_no_line(tmpfs, tmp_path, capsys, workers):
    disk = tmpfs(8)  # the manifest and ~10 episode lines fit; the 20 episodes do not
    argv = EVAL + ["--results-dir", str(disk.path), "--run-name", "r"]
    argv[argv.index("--workers") + 1] = workers
    line = one_line_error(err_of(capsys, argv))
    run = disk.path / "r"
    assert f"cannot write {run / 'episodes.jsonl'}" in line and "no space left" in line
    assert f"{run}" in line and "0 bytes free" in line and "rerun the same command" in line
    n = all_lines_whole(run / "episodes.jsonl")
    assert 0 < n < 20
    assert not no_temp_files(disk.path)
    read_manifest(run / "manifest.json")  # whole
    # resume elsewhere: the copied run goes on from where it stopped
    shutil.copytree(run, tmp_path / "big" / "r")
    assert main(argv[:-4] + ["--results-dir", str(tmp_path / "big"), "--run-name", "r"]) == 0
    records = scan_results(tmp_path / "big" / "r" / "episodes.jsonl").records
    assert len(records) == 20 and len({r.episode_id for r in records}) == 20


def test_disk_full_when_resuming_leaves_the_manifest_and_no_temp_file(tmpfs, capsys):
    disk = tmpfs(16)
    argv = EVAL + ["--results-dir", str(disk.path), "--run-name", "r", "--episodes", "2"]
    assert main(argv) == 0
    before = (disk.path / "r" / "manifest.json").read_bytes()
    disk.fill()
    argv[-1] = "4"
    line = one_line_error(err_of(capsys, argv))
    assert f"cannot write {disk.path / 'r' / 'manifest.json'}" in line and "0 bytes free" in line
    assert (disk.path / "r" / "manifest.json").read_bytes() == before
    assert not no_temp_files(disk.path)


def test_disk_full_while_writing_the_report_keeps_the_old_report_whole(tmpfs, tmp_path, capsys):
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "3"]) == 0
    disk = tmpfs(64)
    out = disk.path / "rep"
    assert main(["report", str(tmp_path / "r"), "--out", str(out), "--format", "html"]) == 0
    old = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"report.md", "report.json", "toy.csv", "report.html", OUTPUTS} <= set(old)
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "6"]) == 0
    disk.fill()
    capsys.readouterr()
    line = one_line_error(err_of(capsys, ["report", str(tmp_path / "r"), "--out", str(out), "--format", "html"]))
    assert "cannot write" in line and str(out) in line and "no space left" in line
    now = {p.name: p.read_bytes() for p in out.iterdir()}
    assert now == old  # every file as it was: none empty, none torn
    assert all(now.values())
    assert not no_temp_files(disk.path)


def test_eval_whose_report_does_not_fit_says_the_run_is_saved(tmpfs, capsys):
    disk = tmpfs(12)  # 20 episodes fit, their report does not
    line = one_line_error(err_of(capsys, EVAL[:-1] + ["--results-dir", str(disk.path), "--run-name", "r"]))
    assert "The run is saved" in line and f"vla-bench report {disk.path / 'r'} --out FOLDER" in line
    assert all_lines_whole(disk.path / "r" / "episodes.jsonl") == 20
    assert not no_temp_files(disk.path)
    for name in ("report.md", "report.json"):
        p = disk.path / "r" / name
        assert not p.exists() or p.stat().st_size > 0


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    p = tmp_path / "f.json"
    atomic_write(p, "old")
    os.chmod(p, 0o644)

    def half(f):
        f.write(b"new but")
        raise RuntimeError("writer died")

    with pytest.raises(RuntimeError):
        atomic_write(p, half)
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["f.json"]
    atomic_write(p, b"new")
    assert p.read_bytes() == b"new" and os.listdir(tmp_path) == ["f.json"]
    assert p.stat().st_mode & 0o777 == 0o666 & ~_umask()  # not mkstemp's 0600
    with pytest.raises(WriteError, match=f"cannot write {tmp_path / 'nope' / 'x'}"):
        atomic_write(tmp_path / "nope" / "x", "data")


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_every_hand_rolled_atomic_write_is_gone():
    """issue #30: one helper; no module writes its own temp file and renames it any more."""
    import re

    root = Path(__file__).resolve().parents[1]
    pattern = re.compile(r"os\.replace\(tmp\s*,|mkstemp\(|\.tmp\W*\)\.write_")
    offenders = [str(p.relative_to(root)) for folder in ("vla_bench", "adapters", "suites")
                 for p in (root / folder).rglob("*.py") if p.name != "fileio.py" and pattern.search(p.read_text())]
    assert offenders == []


# ------------------------------------------------------------------------------------------ 2. read-only

def test_read_only_run_folder_is_a_clear_error_for_resume_and_report(tmpfs, capsys):
    disk = tmpfs(64)
    argv = EVAL + ["--results-dir", str(disk.path), "--run-name", "r", "--episodes", "2"]
    assert main(argv) == 0
    disk.readonly()
    line = one_line_error(err_of(capsys, argv))
    assert f"cannot write to the run directory {disk.path / 'r'}" in line and "--results-dir" in line
    line = one_line_error(err_of(capsys, ["report", str(disk.path / "r")]))
    assert "read-only file system" in line and str(disk.path / "r") in line
    line = one_line_error(err_of(capsys, ["report", str(disk.path / "r"), "--out", str(disk.path / "new")]))
    assert f"cannot create the report folder {disk.path / 'new'}" in line and "--out" in line
    line = one_line_error(err_of(capsys, argv[:-4] + ["--run-name", "fresh"]))
    assert "cannot create the run directory" in line  # what a new run already said


# ------------------------------------------------------------------------------------------ 3. run names

@pytest.mark.parametrize("name, why", [
    ("../../x", "path separator"), ("/abs/x", "path separator"), (".", "not a folder of its own"),
    ("..", "not a folder of its own"), ("a\nb", "non-printable"), ("", "empty"), ("a\\b", "path separator"),
    ("x" * 201, "longer than 200"),
])
def test_run_name_is_one_printable_folder_name(tmp_path, capsys, name, why):
    res = tmp_path / "a" / "b" / "results"
    line = one_line_error(err_of(capsys, EVAL + ["--results-dir", str(res), "--run-name", name]))
    assert "bad --run-name" in line and why in line
    assert not res.exists() and not (tmp_path / "x").exists() and sorted(os.listdir(tmp_path)) == []


def test_a_plain_run_name_still_works(tmp_path):
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "my run-1.2 (ü)", "--episodes", "1"]) == 0
    assert (tmp_path / "my run-1.2 (ü)" / "episodes.jsonl").exists()


def test_report_out_never_overwrites_a_file_vla_bench_did_not_write(tmp_path, capsys):
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "2"]) == 0
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "report.md").write_text("my own notes\n")
    line = one_line_error(err_of(capsys, ["report", str(tmp_path / "r"), "--out", str(mine)]))
    assert f"refusing to overwrite {mine / 'report.md'}" in line
    assert (mine / "report.md").read_text() == "my own notes\n" and os.listdir(mine) == ["report.md"]
    (mine / "report.md").unlink()
    (mine / "report.html").write_text("<p>mine</p>")
    assert main(["report", str(tmp_path / "r"), "--out", str(mine)]) == 0  # md: report.html is not touched
    err_of(capsys, ["report", str(tmp_path / "r"), "--out", str(mine), "--format", "html"])
    assert (mine / "report.html").read_text() == "<p>mine</p>"
    # a folder vla-bench wrote is rewritten; so is a run folder (reports written before the record was kept)
    assert main(["report", str(tmp_path / "r"), "--out", str(tmp_path / "rep"), "--format", "html"]) == 0
    assert main(["report", str(tmp_path / "r"), "--out", str(tmp_path / "rep"), "--format", "html"]) == 0
    (tmp_path / "r" / OUTPUTS).unlink(missing_ok=True)
    assert main(["report", str(tmp_path / "r")]) == 0


# ------------------------------------------------------------------------------------------ 6. secrets

class Cams(ToyExpert):
    """A policy with a list option named like a key, and a secret of its own."""

    secret_options = ("hub_pat",)
    seen = None

    def __init__(self, image_keys=("rgb_static",), hub_pat: str = "", api_key: str = ""):
        super().__init__()
        if not isinstance(image_keys, (list, tuple)):
            raise TypeError(f"image_keys must be a list, got {image_keys!r}")
        self.image_keys = list(image_keys)


def test_image_keys_is_an_option_not_a_secret(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys.modules[__name__], "Cams", Cams)
    argv = ["eval", "--suite", TOY, "--policy", f"{__name__}:Cams", "--workers", "0", "--no-progress",
            "--no-report", "--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "1",
            "--policy-arg", "image_keys=[rgb_static]", "--policy-arg", "hub_pat=0123secret",
            "--policy-arg", "api_key=k3y"]
    monkeypatch.setattr(sys, "argv", ["vla-bench", *argv])
    assert main(argv) == 0
    text = (tmp_path / "r" / "manifest.json").read_text()
    m = json.loads(text)
    assert m["policy_config"]["options"]["image_keys"] == ["rgb_static"]
    assert m["policy_built"]["options"]["image_keys"] == ["rgb_static"]
    assert m["policy_config"]["options"]["hub_pat"] == "<set>" and m["policy_config"]["options"]["api_key"] == "<set>"
    assert "0123secret" not in text and "k3y" not in text
    assert "image_keys=[rgb_static]" in m["sessions"][0]["argv"]
    assert "hub_pat=<redacted>" in m["sessions"][0]["argv"]


# ------------------------------------------------------------------------------------------ 7. smaller

@pytest.mark.parametrize("flag, value, words", [
    ("--episode-timeout", "-1", "--episode-timeout must be a positive number"),
    ("--episode-timeout", "0", "--episode-timeout must be a positive number"),
    ("--episode-timeout", "nan", "--episode-timeout must be a positive number"),
    ("--workers", "-2", "--workers must be >= 0"),
    ("--max-batch", "0", "--max-batch must be >= 1"),
])
def test_bad_numbers_are_refused_before_any_episode(tmp_path, capsys, flag, value, words):
    argv = EVAL + ["--results-dir", str(tmp_path), "--run-name", "r"]
    if flag in argv:
        argv[argv.index(flag) + 1] = value
    else:
        argv += [flag, value]
    assert words in one_line_error(err_of(capsys, argv))
    assert not (tmp_path / "r").exists()


class Wild(ToyExpert):
    value = 1e30

    def act(self, obs):
        a = super().act(obs)
        a[..., 0] = self.value
        return a


class Loud(Wild):
    value = 1.5  # outside [-1, 1] but plausible: the suite decides (the toy env clips)


def test_an_absurd_action_fails_its_episode_with_the_reason(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "Wild", Wild)
    monkeypatch.setattr(sys.modules[__name__], "Loud", Loud)
    run = evaluate(EvalConfig(suite=TOY, policy=f"{__name__}:Wild", suite_options={"num_episodes": 1},
                              workers=0, results_dir=str(tmp_path), run_name="w", progress=False))
    (r,) = scan_results(run / "episodes.jsonl").records
    assert not r.success and "1e+30 in action 0 of the chunk, dimension 0" in r.error
    assert "more than 100x outside the action space [-1, 1]" in r.error
    run = evaluate(EvalConfig(suite=TOY, policy=f"{__name__}:Loud", suite_options={"num_episodes": 1},
                              workers=0, results_dir=str(tmp_path), run_name="l", progress=False))
    (r,) = scan_results(run / "episodes.jsonl").records
    assert r.error is None


def test_a_policy_whose_constructor_raises_is_one_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "brokenpol.py").write_text(
        "from vla_bench.testing import ToyExpert\n\nclass P(ToyExpert):\n    def __init__(self):\n"
        "        raise RuntimeError('no GPU here')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for workers in ("0", "1"):
        argv = EVAL + ["--results-dir", str(tmp_path / "res"), "--policy", "brokenpol:P"]
        argv[argv.index("--workers") + 1] = workers
        line = one_line_error(err_of(capsys, argv))
        assert "policy 'brokenpol:P' could not be built: RuntimeError: no GPU here" in line
        assert f"{tmp_path / 'brokenpol.py'}, line 5" in line
    sys.modules.pop("brokenpol", None)


def test_markdown_report_escapes_html_from_labels(tmp_path, capsys):
    label = '<img src=x onerror="alert(1)"> A|B &amp; <b>'
    assert main(EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "2", "--label", label]) == 0
    assert main(["report", str(tmp_path / "r")]) == 0
    md = (tmp_path / "r" / "report.md").read_text()
    assert "<img" not in md and "<b>" not in md and "&amp;amp;" in md
    assert "&lt;img src=x" in md and "A\\|B" in md
    assert "<img" not in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ 5. checkpoints

@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    import torch

    from vla_bench.adapters.udvla.checkpoint import save_bundle
    from vla_bench.registry import make_policy

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    p = make_policy("udvla", steps=2)
    folder = tmp_path_factory.mktemp("ck") / "bundle"
    save_bundle(folder, p.backbone, {"chunk": 10}, normalizer=p.normalizer, fast=p.fast, vq=p.vq)
    torch.set_num_threads(n)
    return folder


def _truncate(path: Path, keep: float = 0.5) -> None:
    os.truncate(path, int(path.stat().st_size * keep))


@pytest.mark.udvla
@pytest.mark.parametrize("damage, file, words", [
    ("truncate", "udvla.json", "is damaged: not valid JSON"),
    ("empty", "udvla.json", "is damaged: not valid JSON"),
    ("truncate", "model.safetensors", "is damaged: not a complete safetensors file"),
    ("truncate", "vq.safetensors", "is damaged: not a complete safetensors file"),
    ("delete", "vq.safetensors", "is missing"),
    ("truncate", "fast/processor_config.json", "is damaged: not valid JSON"),
    ("truncate", "fast/tokenizer.json", "is damaged"),
    ("swap", "model.safetensors", "does not match the model"),
])
def test_a_damaged_checkpoint_names_the_file(bundle, tmp_path, capsys, damage, file, words):
    from vla_bench.registry import make_policy
    from vla_bench.types import VlaBenchError

    ck = tmp_path / "ck"
    shutil.copytree(bundle, ck)
    target = ck / file
    if damage == "truncate":
        _truncate(target)
    elif damage == "empty":
        target.write_bytes(b"")
    elif damage == "delete":
        target.unlink()
    else:  # another model's weights (the image tokenizer's) under the model's name
        shutil.copy(ck / "vq.safetensors", target)
    with pytest.raises(VlaBenchError) as info:
        make_policy("udvla", checkpoint=str(ck))
    msg = str(info.value)
    assert str(target) in msg and words in msg and "\n" not in msg, msg
    if file == "model.safetensors" and damage == "truncate":  # through eval, in a worker process: one line too
        line = one_line_error(err_of(capsys, ["eval", "--suite", TOY, "--policy", "udvla", "--policy-arg",
                                              f"checkpoint={ck}", "--workers", "1", "--no-progress",
                                              "--results-dir", str(tmp_path / "res")]))
        assert line.startswith("vla-bench: error: could not start a worker: weights file") and str(target) in line


@pytest.mark.udvla
@pytest.mark.parametrize("content", [[], ["README.txt", "pytorch_model.bin"]])
def test_an_empty_or_unrecognised_folder_says_what_a_checkpoint_holds(tmp_path, content):
    from vla_bench.registry import make_policy
    from vla_bench.types import VlaBenchError

    for name in content:
        (tmp_path / name).write_text("x")
    with pytest.raises(VlaBenchError) as info:
        make_policy("udvla", checkpoint=str(tmp_path))
    msg = str(info.value)
    assert f"{tmp_path} is not a checkpoint: expected udvla.json + model.safetensors" in msg
    assert "config.json + model.safetensors" in msg
    assert ("holds nothing" in msg) if not content else ("README.txt, pytorch_model.bin" in msg)


def test_temp_files_a_killed_writer_left_are_removed_on_resume(tmp_path):
    argv = EVAL + ["--results-dir", str(tmp_path), "--run-name", "r", "--episodes", "2"]
    assert main(argv) == 0
    run = tmp_path / "r"
    for name in (".manifest.json.x1y2z3.tmp", "manifest.json.tmp", ".episodes.jsonl.a.tmp"):
        (run / name).write_text("half")
    (run / "mine.tmp").write_text("not ours")  # not a name vla-bench writes: kept
    argv[-1] = "3"
    assert main(argv) == 0
    assert sorted(p.name for p in run.iterdir() if "tmp" in p.name) == ["mine.tmp"]
