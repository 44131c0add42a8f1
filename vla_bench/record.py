"""`vla-bench record`: roll a policy (e.g. a scripted expert) through the normal runner and write what it did
as a LeRobot dataset (format v3.0).

How it stays crash-safe and resumable: the run itself is an ordinary evaluation run under
``DATASET/.record/run`` (manifest, ``episodes.jsonl``; a rerun skips finished episodes). Inside each worker a
``RecordObserver`` stages every finished episode as one ``.record/staged/<episode_id>.npz``, written to a
temporary name and renamed (atomic), *before* the driver appends the episode's result. After the run the
LeRobot files are (re)built from the staged episodes whose final attempt has no error, in episode order, into
``.record/build`` and then moved into place; a killed build is simply redone. So a killed recording loses at
most the episodes in flight, and no episode appears twice or half.

Layout (LeRobot ``CODEBASE_VERSION = "v3.0"``, ``lerobot/datasets/utils.py``, as LeRobot 0.4.4 writes it)::

    meta/info.json  meta/stats.json  meta/tasks.parquet  meta/episodes/chunk-000/file-000.parquet
    data/chunk-CCC/file-FFF.parquet                                  (rolls over at data_files_size_in_mb, 100)
    videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4       (rolls over at video_files_size_in_mb, 200)

``meta/episodes`` has per-episode ``stats/<feature>/<stat>`` for every feature, images included (min, max,
mean, std, count in frames, q01 q10 q50 q90 q99, computed as LeRobot's ``compute_episode_stats``), and
``stats.json`` is their aggregate (LeRobot's ``aggregate_stats``), so LeRobot's own ``delete_episodes`` /
``split_dataset`` rebuild the same stats. ``fps`` is an integer.

One LeRobot episode = one rollout (for CALVIN a chain of five subtasks). Frames are the (observation, executed
action) pairs; by default only the frames of successful subtasks are kept (``keep="success"``), so an episode
may hold several segments: ``subtask_position`` (position in the chain; not ``subtask_index``, which LeRobot
reads as an index into ``meta/subtasks.parquet``), ``subtask_frame_index`` (frame within its subtask) and
``subtask_length`` give the boundaries; ``task_index`` is the instruction of the frame's subtask.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vla_bench.runner import EvalConfig, Selection, add_selection_arguments, evaluate, prepare, selection_from_args
from vla_bench.types import (
    EpisodeResult,
    EpisodeSpec,
    Observation,
    StepResult,
    VlaBenchError,
)

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
OBSERVER = "vla_bench.record:RecordObserver"
KEEP = ("success", "all")
SOURCE_KEY = "vla_bench"  # info.json: where the episodes came from (suite, split, fingerprint, episode ids)


def _resize(img: np.ndarray, size: int | None) -> np.ndarray:
    img = np.asarray(img, dtype=np.uint8)
    if size is None or img.shape[:2] == (size, size):
        return img
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.BICUBIC))


def _atomic_write(path: Path, write) -> None:
    from vla_bench.fileio import atomic_write

    atomic_write(path, write)


class RecordObserver:
    """Collects (observation, action) pairs of one episode in a worker and stages them atomically at its end.

    Built in the worker from ``Job.observers`` data (a factory path and these keyword arguments)."""

    def __init__(self, folder: str, image_size: int | None = None, keep: str = "success",
                 subtasks: list[str] | None = None, cameras: list[str] | None = None):
        if keep not in KEEP:
            raise VlaBenchError(f"record: keep must be one of {', '.join(KEEP)}, got {keep!r}")
        self.folder, self.image_size, self.keep = Path(folder), image_size, keep
        self.subtasks = set(subtasks) if subtasks else None
        self.cameras = list(cameras) if cameras else None
        self.frames: list[dict[str, Any]] = []
        self.pending: Observation | None = None
        self.spec: EpisodeSpec | None = None

    def start(self, spec: EpisodeSpec, obs: Observation) -> None:
        self.spec, self.pending, self.frames = spec, obs, []

    def act(self, action) -> None:
        """The action about to be executed on the pending observation."""
        obs = self.pending
        if obs is None:
            return
        cams = self.cameras or sorted(obs.images)
        missing = [c for c in cams if c not in obs.images]
        if missing:
            raise VlaBenchError(f"record: the observation has no camera {missing[0]!r} (it has {sorted(obs.images)})")
        self.frames.append({"images": {c: _resize(obs.images[c], self.image_size) for c in cams},
                            "state": np.asarray(obs.proprio, dtype=np.float32).reshape(-1),
                            "action": np.asarray(action, dtype=np.float32).reshape(-1),
                            "subtask_index": int(obs.subtask_index), "subtask": obs.subtask or "",
                            "instruction": obs.instruction or ""})

    def step(self, obs: Observation, res: StepResult) -> None:
        self.pending = obs

    def end(self, result: EpisodeResult) -> None:
        frames, self.frames, self.pending = self.frames, [], None
        if result.error is not None or not frames or self.spec is None:
            return
        if result.subtasks:
            ok = [bool(s.success) for s in result.subtasks]
        else:  # single-task suites: the episode's success
            ok = [bool(result.success)]
        n_sub = max(f["subtask_index"] for f in frames) + 1
        ok += [False] * (n_sub - len(ok))
        keep = [f for f in frames if (self.keep == "all" or ok[f["subtask_index"]])
                and (self.subtasks is None or f["subtask"] in self.subtasks)]
        staged = self.folder / f"{result.episode_id.replace('/', '_')}.npz"
        self.folder.mkdir(parents=True, exist_ok=True)
        cams = sorted(frames[0]["images"])
        meta = {"episode_id": result.episode_id, "index": result.index, "task": result.task,
                "suite": self.spec.suite, "split": self.spec.split, "cameras": cams,
                "subtask_success": ok, "success": bool(result.success),
                "subtasks": list(self.spec.subtasks) or [result.task],
                "frame_subtask": [f["subtask"] for f in keep], "frame_instruction": [f["instruction"] for f in keep]}
        arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
        if keep:
            arrays.update(state=np.stack([f["state"] for f in keep]), action=np.stack([f["action"] for f in keep]),
                          subtask_index=np.array([f["subtask_index"] for f in keep], dtype=np.int64))
            for c in cams:
                arrays[f"image:{c}"] = np.stack([f["images"][c] for f in keep])

        _atomic_write(staged, lambda fh: np.savez(fh, **arrays))
        result.metrics["recorded_frames"] = len(keep)


# ---------------------------------------------------------------------------------------------- build


def _final_ok(episodes_jsonl: Path) -> dict[str, int]:
    """episode_id -> index for episodes whose last recorded attempt has no error (damaged lines skipped)."""
    last: dict[str, dict] = {}
    if not episodes_jsonl.exists():
        return {}
    for line in episodes_jsonl.read_text().splitlines():
        try:
            d = json.loads(line)
            last[d["episode_id"]] = d
        except (ValueError, KeyError, TypeError):
            continue
    return {k: int(d.get("index", 0)) for k, d in last.items() if d.get("error") is None}


# Statistics as LeRobot 0.4.4 computes them (``lerobot/datasets/compute_stats.py``): per episode, every
# non-string feature gets min/max/mean/std/count and the quantiles q01/q10/q50/q90/q99, the quantiles read off a
# 5000-bin histogram between the episode's min and max (``RunningQuantileStats``); ``count`` is the number of
# frames. Images are sampled (``sample_indices``), per channel, in [0, 1], shape (3, 1, 1). ``stats.json`` is
# the aggregate of the episodes' stats (``aggregate_stats``: count-weighted means and quantiles, the parallel
# variance), so it is what LeRobot rebuilds after its own ``delete_episodes`` / ``split_dataset``.
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
QUANTILE_BINS = 5000


def _hist_quantiles(col: np.ndarray) -> list[float]:
    """One dimension's quantiles from a histogram of ``QUANTILE_BINS`` bins, interpolated inside a bin. The
    edges are in the column's own float type (float32 for float32 data), as LeRobot's are."""
    edges = np.linspace(col.min() - 1e-10, col.max() + 1e-10, QUANTILE_BINS + 1)
    cumsum = np.cumsum(np.histogram(col, bins=edges)[0])
    out = []
    for q in QUANTILES:
        target = q * len(col)
        i = int(np.searchsorted(cumsum, target))
        if i == 0:
            out.append(float(edges[0]))
        elif i >= len(cumsum):
            out.append(float(edges[-1]))
        else:
            before, inside = cumsum[i - 1], cumsum[i] - cumsum[i - 1]
            out.append(float(edges[i]) if inside == 0
                       else float(edges[i] + (target - before) / inside * (edges[i + 1] - edges[i])))
    return out


def _feature_stats(x: np.ndarray, count: int | None = None) -> dict[str, np.ndarray]:
    """Stats over axis 0 of a (samples, dims) array, as float64 arrays of shape (dims,); count (1,)."""
    raw = np.asarray(x).reshape(len(x), -1)
    raw = raw.astype(np.uint8) if raw.dtype == bool else raw
    x = raw.astype(np.float64)
    st = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
          "count": np.array([len(x) if count is None else count])}
    if len(x) < 2:  # LeRobot's _compute_basic_stats: too few samples for quantiles, they are the mean
        qs = np.repeat(st["mean"][None], len(QUANTILES), 0)
    else:
        qs = np.array([_hist_quantiles(raw[:, d]) for d in range(raw.shape[1])]).T
    st.update({k: qs[i] for i, k in enumerate(QUANTILE_KEYS)})
    return st


def _sample_indices(n: int) -> list[int]:
    """The frames LeRobot samples for an episode's image stats: 100 (or all, if fewer), n**0.75 beyond ~500,
    at most 10000, evenly spaced."""
    k = max(min(100, n), min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int).tolist()


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of one episode's (n, h, w, 3) uint8 frames: sampled frames (downsampled to ~150 px
    when 300 px or more, as LeRobot's ``auto_downsample_height_width``), values in [0, 1], shape (3, 1, 1);
    ``count`` is the number of sampled frames."""
    idx = _sample_indices(len(frames))
    imgs = frames[idx]
    h, w = imgs.shape[1:3]
    if max(h, w) >= 300:
        f = int(w / 150) if w > h else int(h / 150)
        imgs = imgs[:, ::f, ::f]
    st = _feature_stats(imgs.reshape(-1, 3), count=len(idx))
    return {k: v if k == "count" else (v / 255.0).reshape(3, 1, 1) for k, v in st.items()}


def _aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """The dataset's stats from the episodes' (LeRobot's ``aggregate_feature_stats``)."""
    out = {}
    for key in per_episode[0]:
        sts = [s[key] for s in per_episode]
        stack = lambda stat: np.stack([s[stat] for s in sts])
        counts = stack("count").astype(np.float64)  # (episodes, 1)
        total = counts.sum()
        w = counts.reshape((len(sts),) + (1,) * sts[0]["mean"].ndim)
        mean = (stack("mean") * w).sum(0) / total
        var = ((stack("std") ** 2 + (stack("mean") - mean) ** 2) * w).sum(0) / total
        agg = {"min": stack("min").min(0), "max": stack("max").max(0), "mean": mean, "std": np.sqrt(var),
               "count": np.array([int(total)])}
        agg.update({q: (stack(q) * w).sum(0) / total for q in QUANTILE_KEYS})
        out[key] = agg
    return out


def _tolist(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    w = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p",
                           ffmpeg_params=["-crf", "12", "-g", "2"], ffmpeg_log_level="error")
    try:
        for f in frames:
            w.append_data(f)
    finally:
        w.close()


# ---------------------------------------------------------------------------------------------- files
# Files roll over as LeRobot's writer does it (``LeRobotDataset._save_episode_data`` / ``_save_episode_video``):
# an episode starts a new file when the current one plus the episode would reach the limit (data: the file's
# size plus its mean size per frame times the episode's frames; video: plus the episode's encoded size); the
# file index runs to ``chunks_size - 1``, then the chunk index moves on (``update_chunk_file_indices``).
CHUNKS_SIZE = 1000           # lerobot.datasets.utils.DEFAULT_CHUNK_SIZE
DATA_FILES_SIZE_IN_MB = 100  # DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILES_SIZE_IN_MB = 200  # DEFAULT_VIDEO_FILE_SIZE_IN_MB
DATA_COLUMNS = ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index",
                "subtask_position", "subtask_frame_index", "subtask_length", "next.done", "success")
INT_COLUMNS = ("frame_index", "episode_index", "index", "task_index", "subtask_position", "subtask_frame_index",
               "subtask_length")
BOOL_COLUMNS = ("next.done", "success")


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _load_staged(staged_dir: Path, episodes_jsonl: Path) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """(meta, arrays) of the staged episodes whose final attempt has no error and that kept frames, in order."""
    eps = []
    for eid, _ in sorted(_final_ok(episodes_jsonl).items(), key=lambda kv: kv[1]):
        p = staged_dir / f"{eid.replace('/', '_')}.npz"
        if not p.exists():
            continue
        with np.load(p) as z:
            if "state" not in z:
                continue  # nothing kept (e.g. the first subtask failed)
            eps.append((json.loads(str(z["meta"])), {k: z[k] for k in z.files if k != "meta"}))
    if not eps:
        raise VlaBenchError(f"record: no episode with kept frames under {staged_dir}")
    return eps


def _episode_frames(e: int, start: int, meta: dict, arr: dict[str, np.ndarray], fps: int,
                    tasks: dict[str, int]) -> dict[str, np.ndarray]:
    """The data columns of episode ``e`` (its first frame is the dataset's frame ``start``); adds new tasks."""
    n = len(arr["state"])
    pos = arr["subtask_index"]  # staged name: the position in the chain
    for instr in meta["frame_instruction"]:
        tasks.setdefault(instr, len(tasks))
    seg_frame, seg_len = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    i = 0
    while i < n:
        j = i
        while j < n and pos[j] == pos[i]:
            j += 1
        seg_frame[i:j], seg_len[i:j] = np.arange(j - i), j - i
        i = j
    return {"observation.state": arr["state"].astype(np.float32), "action": arr["action"].astype(np.float32),
            "timestamp": (np.arange(n) / fps).astype(np.float32), "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, e, dtype=np.int64), "index": np.arange(start, start + n, dtype=np.int64),
            "task_index": np.array([tasks[s] for s in meta["frame_instruction"]], dtype=np.int64),
            "subtask_position": pos.astype(np.int64), "subtask_frame_index": seg_frame, "subtask_length": seg_len,
            "next.done": np.arange(n) == n - 1,
            "success": np.array([bool(meta["subtask_success"][s]) for s in pos], dtype=bool)}


def _arrow_table(cols: dict[str, np.ndarray]):
    import pyarrow as pa

    def column(k, x):
        if x.ndim == 2:  # HF datasets Sequence(length=d) = fixed_size_list
            return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), type=pa.float32()), x.shape[1])
        return pa.array(x, type=pa.bool_() if k in BOOL_COLUMNS else pa.int64() if k in INT_COLUMNS
                        else pa.float32())

    return pa.table({k: column(k, cols[k]) for k in DATA_COLUMNS})


def _write_data(build: Path, episodes: list[dict[str, np.ndarray]], size_mb: float,
                chunks_size: int) -> list[dict[str, int]]:
    """Writes the data parquet files (one row group per episode); returns each episode's data/* columns."""
    import pyarrow.parquet as pq

    chunk = file = 0
    writer, path, file_frames, out = None, None, 0, []
    try:
        for cols in episodes:
            table = _arrow_table(cols)
            n = table.num_rows
            if writer is not None:
                size = path.stat().st_size / 1024 ** 2
                if size + size / max(file_frames, 1) * n >= size_mb:
                    writer.close()
                    writer, file_frames = None, 0
                    chunk, file = _next_file(chunk, file, chunks_size)
            if writer is None:
                path = build / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
            writer.write_table(table)
            file_frames += n
            out.append({"data/chunk_index": chunk, "data/file_index": file})
    finally:
        if writer is not None:
            writer.close()
    return out


def _write_videos(build: Path, key: str, episodes: list[np.ndarray], fps: int, size_mb: float,
                  chunks_size: int) -> list[dict[str, Any]]:
    """Writes one camera's video files; returns each episode's videos/<key>/* columns. Each episode is encoded
    alone for its size (the rollover rule), then each file is encoded from its episodes' frames."""
    tmp = build / ".video-episode.mp4"
    chunk = file = 0
    files: list[tuple[tuple[int, int], list[np.ndarray]]] = []
    out, file_mb, t0 = [], 0.0, 0.0
    for frames in episodes:
        _write_video(tmp, frames, fps)
        ep_mb = tmp.stat().st_size / 1024 ** 2
        if files and file_mb + ep_mb >= size_mb:
            chunk, file = _next_file(chunk, file, chunks_size)
            file_mb, t0 = 0.0, 0.0
        if not files or files[-1][0] != (chunk, file):
            files.append(((chunk, file), []))
        files[-1][1].append(frames)
        file_mb += ep_mb
        out.append({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t0 + len(frames) / fps})
        t0 += len(frames) / fps
    tmp.unlink(missing_ok=True)
    for (c, f), parts in files:
        _write_video(build / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f), np.concatenate(parts),
                     fps)
    return out


def _features(cams: list[str], sizes: dict[str, tuple[int, int]], state_dim: int, action_dim: int,
              fps: int) -> dict[str, Any]:
    features: dict[str, Any] = {}
    for c in cams:
        h, w = sizes[c]
        features[f"observation.images.{c}"] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    for k in DATA_COLUMNS[2:]:
        dtype = "bool" if k in BOOL_COLUMNS else "int64" if k in INT_COLUMNS else "float32"
        features[k] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def _episode_row(e: int, meta: dict, cols: dict[str, np.ndarray], tasks: dict[str, int],
                 stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """meta/episodes' row of episode ``e`` without its data/ and videos/ columns."""
    n = len(cols["index"])
    row = {"episode_index": e, "tasks": sorted(set(meta["frame_instruction"]), key=tasks.get), "length": n,
           "dataset_from_index": int(cols["index"][0]), "dataset_to_index": int(cols["index"][0]) + n,
           "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
           "source_episode_id": meta["episode_id"], "source_index": meta["index"], "source_task": meta["task"],
           "subtasks": meta["subtasks"], "subtask_success": meta["subtask_success"],
           "source_success": meta["success"]}
    for key, st in _tolist(stats).items():  # LeRobot's flatten_dict({"stats": ...}): stats/<feature>/<stat>
        row.update({f"stats/{key}/{s}": v for s, v in st.items()})
    return row


def _check_fps(fps: float) -> int:
    if abs(fps - round(fps)) > 1e-9 or round(fps) <= 0:
        raise VlaBenchError(f"record: LeRobot stores fps as a positive integer, the control rate is {fps}")
    return int(round(fps))


def build_dataset(root: Path, fps: float, robot_type: str = "", staged_dir: Path | None = None,
                  episodes_jsonl: Path | None = None, source: dict[str, Any] | None = None, *,
                  data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
                  video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB,
                  chunks_size: int = CHUNKS_SIZE) -> dict[str, Any]:
    """(Re)build the LeRobot v3.0 files of ``root`` from its staged episodes; returns info.json's dict.

    ``source`` (suite, split, suite options, protocol fingerprint, selection) is stored as info.json's
    ``vla_bench`` entry with ``episode_ids``: the official ids of the episodes the dataset holds, in its order."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, fps = Path(root), _check_fps(fps)
    eps = _load_staged(staged_dir or root / ".record" / "staged",
                       episodes_jsonl or root / ".record" / "run" / "episodes.jsonl")
    cams = eps[0][0]["cameras"]
    tasks: dict[str, int] = {}
    frames, rows, ep_stats, start = [], [], [], 0
    for e, (meta, arr) in enumerate(eps):
        cols = _episode_frames(e, start, meta, arr, fps, tasks)
        st = {f"observation.images.{c}": _image_stats(arr[f"image:{c}"]) for c in cams}
        st.update({k: _feature_stats(cols[k]) for k in DATA_COLUMNS})
        frames.append(cols)
        ep_stats.append(st)
        rows.append(_episode_row(e, meta, cols, tasks, st))
        start += len(cols["index"])

    build = root / ".record" / "build"
    shutil.rmtree(build, ignore_errors=True)
    build.mkdir(parents=True)
    for row, loc in zip(rows, _write_data(build, frames, data_files_size_in_mb, chunks_size)):
        row.update(loc)
    for c in cams:
        key = f"observation.images.{c}"
        locs = _write_videos(build, key, [arr[f"image:{c}"] for _, arr in eps], fps, video_files_size_in_mb,
                             chunks_size)
        for row, loc in zip(rows, locs):
            row.update(loc)
    epath = build / EPISODES_PATH.format(chunk_index=0, file_index=0)
    epath.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), epath)
    pd.DataFrame({"task_index": list(tasks.values())},
                 index=pd.Index(list(tasks), name="task")).to_parquet(build / TASKS_PATH)

    sizes = {c: eps[0][1][f"image:{c}"].shape[1:3] for c in cams}
    features = _features(cams, sizes, frames[0]["observation.state"].shape[1], frames[0]["action"].shape[1], fps)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or None, "total_episodes": len(eps),
            "total_frames": start, "total_tasks": len(tasks), "chunks_size": chunks_size,
            "data_files_size_in_mb": data_files_size_in_mb, "video_files_size_in_mb": video_files_size_in_mb,
            "fps": fps, "splits": {"train": f"0:{len(eps)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features}
    if source is not None:
        info[SOURCE_KEY] = {**source, "episode_ids": [meta["episode_id"] for meta, _ in eps]}
    (build / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (build / "meta" / "stats.json").write_text(json.dumps(_tolist(_aggregate_stats(ep_stats)), indent=4))
    for name in ("data", "videos", "meta"):  # a kill here leaves the staged episodes: the next run rebuilds
        shutil.rmtree(root / name, ignore_errors=True)
        os.replace(build / name, root / name)
    shutil.rmtree(build, ignore_errors=True)
    return info


# ---------------------------------------------------------------------------------------------- driver


@dataclass(kw_only=True)
class RecordConfig(Selection):
    policy: str
    out: str
    policy_options: dict[str, Any] = field(default_factory=dict)
    workers: int = 1
    image_size: int | None = 64
    keep: str = "success"
    subtasks: list[str] | None = None      # keep only frames of these subtasks
    cameras: list[str] | None = None       # default: the suite's official cameras
    render_size: int | None = None         # render at this size (default: the protocol's)
    progress: bool = True


def record(cfg: RecordConfig) -> dict[str, Any]:
    """Run (or resume) the recording and (re)build the dataset; returns info.json's dict."""

    root = Path(cfg.out)
    rec = root / ".record"
    staged = rec / "staged"
    ecfg = EvalConfig(**cfg.selection(), policy=cfg.policy, policy_options=cfg.policy_options, workers=cfg.workers,
                      run_name="run", results_dir=str(rec), progress=cfg.progress, label=f"record-{cfg.policy}",
                      image_size=cfg.render_size,
                      observers=((OBSERVER, {"folder": str(staged.resolve()), "image_size": cfg.image_size,
                                             "keep": cfg.keep, "subtasks": cfg.subtasks,
                                             "cameras": cfg.cameras}),))
    prepared = prepare(ecfg)
    suite, split, protocol, manifest = prepared.suite, prepared.split, prepared.protocol, prepared.manifest
    evaluate(ecfg, prepared=prepared)
    source = {"suite": suite.name, "split": split, "suite_options": manifest.suite_options,
              "protocol_fingerprint": protocol.fingerprint(), "policy": cfg.policy, "dataset": str(root.resolve())}
    info = build_dataset(root, float(protocol.control_hz), robot_type=cfg.suite, source=source)
    print(f"record: {info['total_episodes']} episodes, {info['total_frames']} frames, {info['total_tasks']} "
          f"tasks -> {root}", file=sys.stderr)
    return info


def dataset_source(root) -> dict[str, Any] | None:
    """What a ``vla-bench record`` dataset says about its episodes (info.json's ``vla_bench`` entry: suite,
    split, protocol fingerprint, ``episode_ids``); None for a dataset recorded elsewhere or before it was kept."""
    path = Path(root) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    src = info.get(SOURCE_KEY) if isinstance(info, dict) else None
    return dict(src) if isinstance(src, dict) and isinstance(src.get("episode_ids"), list) else None


def add_record_parser(sub) -> None:
    p = sub.add_parser("record", help="roll a policy through the runner and write a LeRobot v3.0 dataset "
                                      "(resumes if the dataset folder exists)")
    add_selection_arguments(p)
    p.add_argument("--policy", default=None, help="default: the suite's scripted expert (e.g. calvin-expert)")
    p.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--subtask", action="append", dest="subtasks",
                   help="keep only the frames of this subtask (repeatable; default: all)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--image-size", type=int, default=64, help="square size of the stored images (default 64)")
    p.add_argument("--render-size", type=int, help="render at this size instead of the protocol's")
    p.add_argument("--camera", action="append", dest="cameras", help="camera to store (default: the suite's)")
    p.add_argument("--keep", choices=KEEP, default="success",
                   help="success: only the frames of successful subtasks (default); all: every frame")
    p.add_argument("--no-progress", action="store_true")


def cmd_record(args) -> int:
    from vla_bench.registry import parse_options

    from vla_bench.registry import default_policy

    policy = args.policy or default_policy(args.suite)
    info = record(RecordConfig(
        **selection_from_args(args), policy=policy, out=args.out,
        policy_options=parse_options(args.policy_arg, "--policy-arg"), workers=args.workers,
        image_size=args.image_size, keep=args.keep, subtasks=args.subtasks, cameras=args.cameras,
        render_size=args.render_size, progress=not args.no_progress))
    print(json.dumps({k: info[k] for k in ("total_episodes", "total_frames", "total_tasks", "fps")}))
    return 0
