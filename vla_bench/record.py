"""`vla-bench record`: roll a policy (e.g. a scripted expert) through the normal runner and write what it did
as a LeRobot dataset (format v3.0).

How it stays crash-safe and resumable: the run itself is an ordinary evaluation run under
``DATASET/.record/run`` (manifest, ``episodes.jsonl``; a rerun skips finished episodes). Inside each worker a
``RecordObserver`` stages every finished episode as one ``.record/staged/<episode_id>.npz``, written to a
temporary name and renamed (atomic), *before* the driver appends the episode's result. After the run the
LeRobot files are (re)built from the staged episodes whose final attempt has no error, in episode order, into
``.record/build`` and then moved into place; a killed build is simply redone. So a killed recording loses at
most the episodes in flight, and no episode appears twice or half.

Layout (LeRobot ``CODEBASE_VERSION = "v3.0"``, ``lerobot/datasets/utils.py``)::

    meta/info.json  meta/stats.json  meta/tasks.parquet  meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-000.parquet
    videos/observation.images.<camera>/chunk-000/file-000.mp4     (all episodes, concatenated)

One LeRobot episode = one rollout (for CALVIN a chain of five subtasks). Frames are the (observation, executed
action) pairs; by default only the frames of successful subtasks are kept (``keep="success"``), so an episode
may hold several segments: ``subtask_index`` (position in the chain), ``subtask_frame_index`` (frame within its
subtask) and ``subtask_length`` give the boundaries; ``task_index`` is the instruction of the frame's subtask.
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


def _stats(x: np.ndarray) -> dict[str, list]:
    x = np.asarray(x, dtype=np.float64)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [int(x.shape[0])],
            "q01": np.quantile(x, 0.01, axis=0).tolist(), "q99": np.quantile(x, 0.99, axis=0).tolist()}


def _image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per channel over all pixels, values in [0, 1], shape (3, 1, 1) as LeRobot writes them."""
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    st = _stats(x)
    return {k: (v if k == "count" else [[[c]] for c in v]) for k, v in st.items()}


def _write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    w = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p",
                           ffmpeg_params=["-crf", "12", "-g", "2"], ffmpeg_log_level="error")
    try:
        for f in frames:
            w.append_data(f)
    finally:
        w.close()


def build_dataset(root: Path, fps: float, robot_type: str = "", staged_dir: Path | None = None,
                  episodes_jsonl: Path | None = None, source: dict[str, Any] | None = None) -> dict[str, Any]:
    """(Re)build the LeRobot v3.0 files of ``root`` from its staged episodes; returns info.json's dict.

    ``source`` (suite, split, suite options, protocol fingerprint, selection) is stored as info.json's
    ``vla_bench`` entry with ``episode_ids``: the official ids of the episodes the dataset holds, in its order."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    staged_dir = staged_dir or root / ".record" / "staged"
    episodes_jsonl = episodes_jsonl or root / ".record" / "run" / "episodes.jsonl"
    ok = _final_ok(episodes_jsonl)
    eps = []
    for eid, idx in sorted(ok.items(), key=lambda kv: kv[1]):
        p = staged_dir / f"{eid.replace('/', '_')}.npz"
        if not p.exists():
            continue
        with np.load(p) as z:
            meta = json.loads(str(z["meta"]))
            if "state" not in z:
                continue  # nothing kept (e.g. the first subtask failed)
            eps.append((meta, {k: z[k] for k in z.files if k != "meta"}))
    if not eps:
        raise VlaBenchError(f"record: no episode with kept frames under {staged_dir}")
    cams = eps[0][0]["cameras"]
    tasks: dict[str, int] = {}
    rows: dict[str, list] = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index",
                                             "episode_index", "index", "task_index", "subtask_index",
                                             "subtask_frame_index", "subtask_length", "next.done", "success")}
    ep_rows, videos = [], {c: [] for c in cams}
    start = 0
    for e, (meta, arr) in enumerate(eps):
        n = len(arr["state"])
        sub = arr["subtask_index"]
        for instr in meta["frame_instruction"]:
            tasks.setdefault(instr, len(tasks))
        seg_start = np.zeros(n, dtype=np.int64)
        seg_len = np.zeros(n, dtype=np.int64)
        i = 0
        while i < n:
            j = i
            while j < n and sub[j] == sub[i]:
                j += 1
            seg_start[i:j] = np.arange(j - i)
            seg_len[i:j] = j - i
            i = j
        rows["observation.state"] += list(arr["state"].astype(np.float32))
        rows["action"] += list(arr["action"].astype(np.float32))
        rows["timestamp"] += list((np.arange(n) / fps).astype(np.float32))
        rows["frame_index"] += list(range(n))
        rows["episode_index"] += [e] * n
        rows["index"] += list(range(start, start + n))
        rows["task_index"] += [tasks[s] for s in meta["frame_instruction"]]
        rows["subtask_index"] += sub.tolist()
        rows["subtask_frame_index"] += seg_start.tolist()
        rows["subtask_length"] += seg_len.tolist()
        rows["next.done"] += [k == n - 1 for k in range(n)]
        rows["success"] += [bool(meta["subtask_success"][s]) for s in sub]
        t0 = sum(len(v) for v in videos[cams[0]]) / fps
        ep = {"episode_index": e, "tasks": sorted(set(meta["frame_instruction"]), key=tasks.get), "length": n,
              "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": start,
              "dataset_to_index": start + n}
        for c in cams:
            key = f"observation.images.{c}"
            ep.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                       f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t0 + n / fps})
            videos[c].append(arr[f"image:{c}"])
        ep.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   "source_episode_id": meta["episode_id"], "source_index": meta["index"],
                   "source_task": meta["task"], "subtasks": meta["subtasks"],
                   "subtask_success": meta["subtask_success"], "source_success": meta["success"]})
        for k, x in (("observation.state", arr["state"]), ("action", arr["action"])):
            for s, v in _stats(x).items():
                ep[f"stats/{k}/{s}"] = v
        ep_rows.append(ep)
        start += n
    total = start
    state_dim, action_dim = len(rows["observation.state"][0]), len(rows["action"][0])

    build = root / ".record" / "build"
    shutil.rmtree(build, ignore_errors=True)
    (build / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (build / "data" / "chunk-000").mkdir(parents=True)
    f32 = lambda d: pa.list_(pa.float32(), d)  # HF datasets Sequence(length=d) = fixed_size_list
    table = pa.table({
        "observation.state": pa.array([r.tolist() for r in rows["observation.state"]], type=f32(state_dim)),
        "action": pa.array([r.tolist() for r in rows["action"]], type=f32(action_dim)),
        "timestamp": pa.array(rows["timestamp"], type=pa.float32()),
        "frame_index": pa.array(rows["frame_index"], type=pa.int64()),
        "episode_index": pa.array(rows["episode_index"], type=pa.int64()),
        "index": pa.array(rows["index"], type=pa.int64()),
        "task_index": pa.array(rows["task_index"], type=pa.int64()),
        "subtask_index": pa.array(rows["subtask_index"], type=pa.int64()),
        "subtask_frame_index": pa.array(rows["subtask_frame_index"], type=pa.int64()),
        "subtask_length": pa.array(rows["subtask_length"], type=pa.int64()),
        "next.done": pa.array(rows["next.done"], type=pa.bool_()),
        "success": pa.array(rows["success"], type=pa.bool_()),
    })
    pq.write_table(table, build / DATA_PATH.format(chunk_index=0, file_index=0))
    pq.write_table(pa.Table.from_pylist(ep_rows), build / EPISODES_PATH.format(chunk_index=0, file_index=0))
    tdf = pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name="task"))
    tdf.to_parquet(build / TASKS_PATH)

    features: dict[str, Any] = {}
    stats: dict[str, Any] = {}
    for c in cams:
        key = f"observation.images.{c}"
        frames = np.concatenate(videos[c])
        h, w = frames.shape[1:3]
        _write_video(build / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0), frames, fps)
        features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                         "info": {"video.height": h, "video.width": w, "video.codec": "h264",
                                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                  "video.channels": 3, "has_audio": False}}
        stats[key] = _image_stats(frames)
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": None}
    for k in ("timestamp",):
        features[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index", "subtask_index", "subtask_frame_index",
              "subtask_length"):
        features[k] = {"dtype": "int64", "shape": [1], "names": None}
    for k in ("next.done", "success"):
        features[k] = {"dtype": "bool", "shape": [1], "names": None}
    stats["observation.state"] = _stats(np.stack(rows["observation.state"]))
    stats["action"] = _stats(np.stack(rows["action"]))
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index", "subtask_index"):
        stats[k] = _stats(np.asarray(rows[k], dtype=np.float64)[:, None])
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or None, "total_episodes": len(eps),
            "total_frames": total, "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{len(eps)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features}
    if source is not None:
        info[SOURCE_KEY] = {**source, "episode_ids": [meta["episode_id"] for meta, _ in eps]}
    (build / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (build / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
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
    source = {"suite": suite.name, "split": split, "suite_options": manifest["suite_options"],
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
    p.add_argument("--policy", default=None, help="default: the suite's scripted expert (SUITE-expert)")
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

    policy = args.policy or f"{args.suite}-expert"
    info = record(RecordConfig(
        **selection_from_args(args), policy=policy, out=args.out,
        policy_options=parse_options(args.policy_arg, "--policy-arg"), workers=args.workers,
        image_size=args.image_size, keep=args.keep, subtasks=args.subtasks, cameras=args.cameras,
        render_size=args.render_size, progress=not args.no_progress))
    print(json.dumps({k: info[k] for k in ("total_episodes", "total_frames", "total_tasks", "fps")}))
    return 0
