"""Synthetic run directories (RunStore, no simulator) for the report, HTML and compare tests."""
from __future__ import annotations

import random
import shutil
from pathlib import Path

import numpy as np

from vla_bench.store import RunStore
from vla_bench.types import EpisodeResult, SubtaskResult

CALVIN_TASKS = ["open_drawer", "lift_red_block_table", "place_in_drawer", "turn_on_led", "move_slider_left",
                "rotate_blue_block_right", "push_pink_block_left", "close_drawer"]
SIMPLER_TASKS = ["PutSpoonOnTableClothInScene-v1", "PutCarrotOnPlateInScene-v1",
                 "StackGreenCubeOnYellowCubeBakedTexInScene-v1", "PutEggplantInBasketScene-v1"]


def fake_run(root, suite, split, policy, results, fingerprint="fp1", deviations=(), label=None, warnings=(),
             constants=None):
    manifest = {"suite": suite, "split": split, "policy": policy, "suite_options": {}, "policy_config": {},
                "protocol_fingerprint": fingerprint, "deviations": list(deviations), "warnings": list(warnings),
                "episodes_requested": len(results), "protocol": {"version": f"{suite}-test", "split": split}}
    if constants:
        manifest["protocol"]["constants"] = dict(constants)
    if label:
        manifest["label"] = label
    store = RunStore.open(Path(root), manifest)
    for r in results:
        store.append(r)
    store.close()
    return Path(root)


def make_video(path: Path, frames: int = 12, size: tuple[int, int] = (48, 64), seed: int = 0) -> Path:
    """A small real H.264 mp4 (a red square moving over noise)."""
    import imageio.v2 as imageio

    h, w = size
    base = (np.random.RandomState(seed).rand(h, w, 3) * 80).astype(np.uint8)
    out = []
    for t in range(frames):
        f = base.copy()
        x = (t * 3) % (w - 8)
        f[h // 2 - 4:h // 2 + 4, x:x + 8] = (230, 30, 30)
        out.append(f)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, out, fps=10, macro_block_size=1)
    return path


def calvin_results(n: int, seed: int = 0, video_dir: Path | None = None, error_every: int = 0,
                   video_frames: int = 12) -> list[EpisodeResult]:
    """n CALVIN-like chains of 5; each has a video (copies of one mp4) when ``video_dir`` is given."""
    rng = random.Random(seed)
    src = make_video(video_dir / "_src.mp4", video_frames) if video_dir is not None else None
    out = []
    for i in range(n):
        chain = rng.sample(CALVIN_TASKS, 5)
        k = min(5, int(rng.expovariate(0.35)))
        err = None
        if error_every and i % error_every == error_every - 1:
            k, err = 0, "RuntimeError: simulator crashed\nTraceback (most recent call last): ..."
        video = None
        if src is not None:
            video = video_dir / f"seq{i:04d}.mp4"
            shutil.copyfile(src, video)
        out.append(EpisodeResult(
            f"seq{i:04d}", i, chain[0], k == 5, subtasks_completed=k, steps=60 * (k + 1),
            subtasks=[SubtaskResult(t, j < k, 60) for j, t in enumerate(chain[: k + 1])], error=err,
            metrics={"chain": chain, "failed_subtask": chain[k] if k < 5 else None, "subtasks_completed": k},
            video=str(video) if video else None))
    if src is not None:
        src.unlink()
    return out


def calvin_run(root, n=20, seed=0, videos=True, **kw):
    root = Path(root)
    results = calvin_results(n, seed, root / "videos" if videos else None, error_every=kw.pop("error_every", 0))
    return fake_run(root, "calvin", kw.pop("split", "ABC_D"), kw.pop("policy", "expert"), results, **kw)


def libero_runs(tmp: Path, rate=(0.9, 0.8, 0.7, 0.6), per_task=5, label=None) -> list[Path]:
    runs = []
    for split, p in zip(["libero_spatial", "libero_object", "libero_goal", "libero_10"], rate):
        res, i = [], 0
        for t in range(3):
            for e in range(per_task):
                res.append(EpisodeResult(f"t{t:02d}_e{e:02d}", i, f"{split} task {t}", e < round(p * per_task),
                                         steps=100))
                i += 1
        runs.append(fake_run(tmp / f"{split}{'-' + label if label else ''}", "libero", split, "p", res,
                             fingerprint=split, label=label))
    return runs


def simpler_run(root, n_per_task=6, seed=0) -> Path:
    rng = random.Random(seed)
    res, i = [], 0
    for task in SIMPLER_TASKS:
        for e in range(n_per_task):
            grasped = rng.random() < 0.7
            res.append(EpisodeResult(f"{task}/{e}", i, task, grasped and rng.random() < 0.6, steps=60,
                                     metrics={"grasped": grasped}))
            i += 1
    return fake_run(root, "simpler", "widowx_bridge", "simpler-expert", res, warnings=("stand-in asset files",))
