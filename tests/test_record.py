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
QUANTILE_KEYS = ("q01", "q10", "q50", "q90", "q99")  # lerobot.datasets.compute_stats.DEFAULT_QUANTILES
STAT_KEYS = {"min", "max", "mean", "std", "count", *QUANTILE_KEYS}


def check_v3(root: Path) -> dict:
    """The files LeRobot v3.0 reads, with the types and cross-references it relies on."""
    info = json.loads((root / "meta/info.json").read_text())
    assert V3_INFO_KEYS <= set(info) and info["codebase_version"] == "v3.0"
    assert DEFAULT_FEATURES | {"observation.state", "action"} <= set(info["features"])
    data = pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").glob("chunk-*/file-*.parquet"))])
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
    for e in eps:  # every episode's rows are in the data file its meta/episodes row names
        f = pq.read_table(root / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                          file_index=e["data/file_index"]))
        assert e["episode_index"] in set(f.column("episode_index").to_pylist())
    stats = json.loads((root / "meta/stats.json").read_text())
    assert STAT_KEYS <= set(stats["action"])
    import imageio.v3 as iio

    for key, feat in info["features"].items():
        if feat["dtype"] != "video":
            continue
        files = sorted({(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps})
        for c, fi in files:  # each file holds its episodes back to back, from_timestamp 0 for the first
            mine = [e for e in eps if (e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) == (c, fi)]
            frames = iio.imread(root / info["video_path"].format(video_key=key, chunk_index=c, file_index=fi))
            assert frames.shape == (sum(e["length"] for e in mine), *feat["shape"])
            assert mine[0][f"videos/{key}/from_timestamp"] == 0
            assert mine[-1][f"videos/{key}/to_timestamp"] == pytest.approx(len(frames) / info["fps"])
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
    first = [s for s, e in zip(data["subtask_position"], data["episode_index"]) if e == 0]
    assert set(first) == {0}
    # boundaries: subtask_frame_index restarts at every subtask
    for e, s, f, n in zip(data["episode_index"], data["subtask_position"], data["subtask_frame_index"],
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


# ---------------------------------------------------------------------------------------------- LeRobot 0.4.4's
# own tools (delete_episodes, split_dataset, lerobot-train) rebuild stats.json from meta/episodes' per-episode
# stats and normalise with any of its quantiles (#28)


def test_stats_match_lerobot_histogram_quantiles_and_aggregation():
    """Reference values from LeRobot 0.4.4's compute_stats.get_feature_stats / aggregate_stats on these inputs."""
    from vla_bench.record import _aggregate_stats, _feature_stats

    a = _feature_stats(np.arange(10, dtype=np.float64) ** 2 / 7)
    b = _feature_stats(np.array([5.0, -1.0, 2.0]))
    assert set(a) == STAT_KEYS and a["count"].tolist() == [10]
    ref_a = {"q01": -1e-10, "q10": -1e-10, "q50": 2.2865142856538054, "q90": 9.143742857200897,
             "q99": 11.57119714295714, "mean": 4.071428571428571, "std": 3.8360534566724933}
    ref_agg = {"q01": -0.2307692308692308, "q10": -0.2307692308692308, "q50": 2.220534065887547,
               "q90": 8.187411428639148, "q99": 10.054758725374722, "mean": 3.593406593406593,
               "std": 3.6695728640029133}
    agg = _aggregate_stats([{"x": a}, {"x": b}])["x"]
    for k, v in ref_a.items():
        assert a[k].tolist() == pytest.approx([v], abs=1e-12), k
    for k, v in ref_agg.items():
        assert agg[k].tolist() == pytest.approx([v], abs=1e-12), k
    assert agg["count"].tolist() == [13] and agg["min"].tolist() == [-1.0] and agg["max"].tolist() == [81 / 7]


def test_per_episode_stats_for_every_feature_in_lerobot_layout(tmp_path):
    out = tmp_path / "d"
    info = record(toy_cfg(out, episodes=3, keep="all"))
    check_v3(out)
    assert isinstance(info["fps"], int) and info["fps"] == 10
    assert info["video_files_size_in_mb"] == 200 and info["data_files_size_in_mb"] == 100
    assert all(f["info"]["video.fps"] == 10 for f in info["features"].values() if f["dtype"] == "video")
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    # the chain position is not called subtask_index (LeRobot: an index into meta/subtasks.parquet)
    assert "subtask_position" in data.column_names and "subtask_index" not in data.column_names
    assert "subtask_index" not in info["features"]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])  # every feature, images and bools included
    for key, feat in info["features"].items():
        assert set(stats[key]) == STAT_KEYS, key
        assert stats[key]["count"] == [info["total_frames"]], key  # frames, not pixels
        for e in eps:
            st = {s: e[f"stats/{key}/{s}"] for s in STAT_KEYS}
            assert st["count"] == [e["length"]], key
            if feat["dtype"] == "video":
                assert np.shape(st["mean"]) == (3, 1, 1) and 0 <= np.min(st["min"]) <= np.max(st["max"]) <= 1
        qs = np.array([stats[key][q] for q in QUANTILE_KEYS], dtype=np.float64).reshape(len(QUANTILE_KEYS), -1)
        assert (np.diff(qs, axis=0) >= -1e-9).all(), key
        # stats.json is the count-weighted aggregate of the episodes' stats, as LeRobot rebuilds it
        w = np.array([e["length"] for e in eps], dtype=np.float64)
        for s in ("mean", *QUANTILE_KEYS):
            per = np.array([e[f"stats/{key}/{s}"] for e in eps], dtype=np.float64)
            want = (per * w.reshape((-1,) + (1,) * (per.ndim - 1))).sum(0) / w.sum()
            assert np.allclose(stats[key][s], want), (key, s)
        assert np.allclose(stats[key]["min"], np.min([e[f"stats/{key}/min"] for e in eps], axis=0))
    # the frame-level stats agree with the data
    done = np.array(data.column("next.done").to_pylist())
    assert stats["next.done"]["mean"] == pytest.approx([done.mean()])
    assert stats["subtask_length"]["max"] == [max(data.column("subtask_length").to_pylist())]


def test_files_roll_over_at_the_size_limits_and_read_back(tmp_path):
    from vla_bench.adapters.floors import read_recording
    from vla_bench.record import build_dataset

    out = tmp_path / "d"
    record(toy_cfg(out, episodes=5, keep="all"))
    one = read_recording(str(out))
    single = pq.read_table(out / "data/chunk-000/file-000.parquet")
    single_size = (out / "data/chunk-000/file-000.parquet").stat().st_size
    # tiny limits: every episode its own file; chunks_size 2 moves to chunk-001 after file-001
    info = build_dataset(out, 10, data_files_size_in_mb=0.001, video_files_size_in_mb=0.001, chunks_size=2)
    assert info["data_files_size_in_mb"] == 0.001 and info["chunks_size"] == 2
    names = sorted(str(p.relative_to(out / "data")) for p in (out / "data").rglob("*.parquet"))
    assert names == ["chunk-000/file-000.parquet", "chunk-000/file-001.parquet", "chunk-001/file-000.parquet",
                     "chunk-001/file-001.parquet", "chunk-002/file-000.parquet"]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    key = "observation.images.top"
    assert [(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps] == [
        (0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    check_v3(out)
    rolled = pa.concat_tables([pq.read_table(out / "data" / n) for n in names])
    assert rolled.equals(single)
    back = read_recording(str(out))  # our own readers
    assert np.array_equal(back.actions, one.actions) and [t for t, _ in back.segments] == [t for t, _ in one.segments]
    pytest.importorskip("torch")
    from vla_bench.adapters.udvla.train_udvla import load_lerobot

    fr = load_lerobot(out, ["top"])
    assert len(fr.images["top"]) == single.num_rows and fr.fps == 10
    assert fr.subtask.tolist() == single.column("subtask_position").to_pylist()
    # a limit of about a third of the single file (whose footer is a large part of it): files of several
    # episodes, in order
    build_dataset(out, 10, data_files_size_in_mb=single_size * 0.3 / 1024 ** 2)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    files = [(e["data/chunk_index"], e["data/file_index"]) for e in eps]
    assert files == sorted(files) and files[0] == files[1] == (0, 0) and len(set(files)) > 1
    check_v3(out)
    assert read_recording(str(out)).actions.tolist() == one.actions.tolist()


def test_fps_must_be_an_integer(tmp_path):
    from vla_bench.record import _check_fps
    from vla_bench.types import VlaBenchError

    assert _check_fps(10.0) == 10 and isinstance(_check_fps(15.0), int)
    with pytest.raises(VlaBenchError, match="integer"):
        _check_fps(7.5)
