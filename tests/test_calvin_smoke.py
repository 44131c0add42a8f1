"""CI smoke rollout: one official CALVIN sequence with both cameras rendered, through the CLI, ending in a table."""
import json

import imageio.v2 as imageio
import numpy as np
import pytest

from vla_bench.cli import main

pytestmark = pytest.mark.calvin


def test_one_sequence_with_cameras_ends_in_report(tmp_path, capsys):
    code = main(["eval", "--suite", "calvin", "--policy", "random", "--episodes", "1", "--workers", "1",
                 "--video", "--results-dir", str(tmp_path), "--run-name", "smoke", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0
    assert "Tasks completed in a row" in out or "| Method" in out
    run = tmp_path / "smoke"
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["suite"] == "calvin" and manifest["split"] == "ABC_D"
    assert manifest["asset_checksums"], "asset checksums are recorded"
    records = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 1 and records[0]["error"] is None
    assert records[0]["steps"] >= 1 and records[0]["subtasks"][0]["success"] in (True, False)
    frames = imageio.mimread(run / "videos" / "seq0000.mp4", memtest=False)
    assert len(frames) == records[0]["steps"] + 1
    first, last = np.asarray(frames[0]), np.asarray(frames[-1])
    assert first.shape[0] == 200 and first.shape[1] == 200 + 84  # static 200x200 beside gripper 84x84
    assert first.std() > 5 and np.abs(first.astype(int) - last.astype(int)).mean() > 0.5
    for name in ("report.md", "calvin.csv", "calvin_per_subtask.csv", "report.json"):
        assert (run / name).exists()
    table = (run / "report.md").read_text()
    assert "| random" in table and "ABC→D" in table
