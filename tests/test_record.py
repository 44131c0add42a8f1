"""`vla-bench record`: LeRobot v3.0 files (checked with pyarrow against the v3.0 layout), success filtering,
resume after kill -9 without duplicated or half episodes, and a real CALVIN recording."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from vla_bench.record import RecordConfig, record

TOY = "vla_bench.testing:ToySuite"
EXPERT = "vla_bench.testing:ToyExpert"
V3_EPISODE_COLUMNS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                      "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                      "meta/episodes/file_index"}
V3_INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
                "features"}
DEFAULT_FEATURES = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def check_v3(root: Path) -> dict:
    """The files LeRobot v3.0 reads, with the types and cross-references it relies on."""
    info = json.loads((root / "meta/info.json").read_text())
    assert V3_INFO_KEYS <= set(info) and info["codebase_version"] == "v3.0"
    assert DEFAULT_FEATURES | {"observation.state", "action"} <= set(info["features"])
    data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0))
    assert set(info["features"]) - {k for k, v in info["features"].items() if v["dtype"] == "video"} == set(
        data.column_names)
    assert data.num_rows == info["total_frames"]
    assert data.schema.field("action").type == pa.list_(pa.float32(), info["features"]["action"]["shape"][0])
    assert data.column("index").to_pylist() == list(range(info["total_frames"]))
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert V3_EPISODE_COLUMNS <= set(eps[0]) and len(eps) == info["total_episodes"]
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pandas()
    assert tasks.index.name == "task" and list(tasks["task_index"]) == list(range(info["total_tasks"]))
    ep_index = np.array(data.column("episode_index").to_pylist())
    for e in eps:
        assert e["length"] == e["dataset_to_index"] - e["dataset_from_index"] == int((ep_index == e["episode_index"]).sum())
        task_names = {tasks.index[i] for i in data.column("task_index").to_pylist()[e["dataset_from_index"]:e["dataset_to_index"]]}
        assert task_names == set(e["tasks"])
    stats = json.loads((root / "meta/stats.json").read_text())
    assert {"min", "max", "mean", "std", "count"} <= set(stats["action"])
    import imageio.v3 as iio

    for key, feat in info["features"].items():
        if feat["dtype"] != "video":
            continue
        frames = iio.imread(root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0))
        assert frames.shape == (info["total_frames"], *feat["shape"])
        last = eps[-1]
        assert last[f"videos/{key}/to_timestamp"] == pytest.approx(info["total_frames"] / info["fps"])
        assert {"video.fps", "video.codec", "video.height", "video.width"} <= set(feat["info"])
    return info


def toy_cfg(out, **kw) -> RecordConfig:
    return RecordConfig(suite=TOY, policy=EXPERT, out=str(out), image_size=16, progress=False, **kw)


def test_toy_record_layout_and_success_filter(tmp_path):
    info = record(toy_cfg(tmp_path / "all", episodes=4, keep="all"))
    check_v3(tmp_path / "all")
    ok = record(toy_cfg(tmp_path / "ok", episodes=4, policy_options={"fail_every": 2}))
    check_v3(tmp_path / "ok")
    data = pq.read_table(tmp_path / "ok/data/chunk-000/file-000.parquet").to_pydict()
    assert all(data["success"]) and ok["total_frames"] < info["total_frames"]
    # episode 0 and 2 fail their second subtask: only subtask 0 of them is kept
    eps = pq.read_table(tmp_path / "ok/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["source_index"] for e in eps] == [0, 1, 2, 3]
    first = [s for s, e in zip(data["subtask_index"], data["episode_index"]) if e == 0]
    assert set(first) == {0}
    # boundaries: subtask_frame_index restarts at every subtask
    for e, s, f, n in zip(data["episode_index"], data["subtask_index"], data["subtask_frame_index"],
                          data["subtask_length"]):
        assert 0 <= f < n


def test_resume_after_kill_no_episode_twice_or_half(tmp_path):
    ref = tmp_path / "ref"
    record(toy_cfg(ref, episodes=12))
    out = tmp_path / "killed"
    cmd = [sys.executable, "-c", (
        "from vla_bench.record import RecordConfig, record;"
        f"record(RecordConfig(suite={TOY!r}, policy={EXPERT!r}, out={str(out)!r}, image_size=16, progress=False,"
        " episodes=12, policy_options={'sleep': 0.02}))")]
    proc = subprocess.Popen(cmd, start_new_session=True)
    staged = out / ".record/staged"
    t0 = time.time()
    while time.time() - t0 < 60 and len(list(staged.glob("*.npz"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    n_staged = len(list(staged.glob("*.npz")))
    assert 3 <= n_staged < 12, "the kill should land mid-recording"
    assert not (out / "meta/info.json").exists()
    record(toy_cfg(out, episodes=12, policy_options={"sleep": 0.02}))  # same command: resumes
    lines = [json.loads(x) for x in (out / ".record/run/episodes.jsonl").read_text().splitlines()]
    assert len({x["episode_id"] for x in lines}) == 12
    a = pq.read_table(ref / "data/chunk-000/file-000.parquet")
    b = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert a.equals(b)
    check_v3(out)
    # a build killed half way (meta gone, a stray temporary file): the next run rebuilds the same files
    import shutil

    shutil.rmtree(out / "meta")
    (staged / ".ep999.npz.1.tmp").write_bytes(b"half")
    record(toy_cfg(out, episodes=12, policy_options={"sleep": 0.02}))
    assert pq.read_table(out / "data/chunk-000/file-000.parquet").equals(a)


@pytest.mark.calvin
def test_calvin_record_articulated(tmp_path):
    pytest.importorskip("pybullet")
    out = tmp_path / "calvin"
    info = record(RecordConfig(suite="calvin", policy="calvin-expert", out=str(out), split="D_D", episodes=1,
                               tasks=["open_drawer"], image_size=32, progress=False,
                               subtasks=["open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
                                         "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led"]))
    check_v3(out)
    assert info["features"]["observation.images.rgb_static"]["shape"] == [32, 32, 3]
    assert info["features"]["observation.images.rgb_gripper"]["shape"] == [32, 32, 3]
    assert info["features"]["observation.state"]["shape"] == [15] and info["features"]["action"]["shape"] == [7]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[0]["source_task"] == "open_drawer"
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pandas()
    assert any("drawer" in t for t in tasks.index)
