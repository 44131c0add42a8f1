"""What a trained UD-VLA bundle learned, measured on the held-out episodes of its dataset
(``TrainConfig.holdout_episodes``): future-frame error against the real frame k steps ahead (and against the
"nothing moves" baseline: the current frame), action-chunk error against the recorded chunk (and against the mean
chunk), decoding calls/s of JD3P, AR, ID and Jacobi, and a PNG of predicted frames.

    python -m vla_bench.adapters.udvla.train_report --data DIR --checkpoint CKPT [--png docs/img/x.png]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def _obs(fr, i, cameras):
    from vla_bench.types import Observation

    return Observation(images={c: fr.images[c][i] for c in cameras}, proprio=fr.state[i],
                       instruction=fr.instruction[i], subtask_index=int(fr.subtask[i]))


def evaluate_bundle(data: str, checkpoint: str, samples: int = 24, steps: int = 24, speed_calls: int = 6,
                    png: str | None = None, seed: int = 0) -> dict:
    from vla_bench.adapters.udvla.policy import UDVLAPolicy
    from vla_bench.adapters.udvla.train_udvla import (
        TrainConfig,
        _to_tensor,
        action_chunks,
        load_lerobot,
        segments,
    )

    from vla_bench.types import ActionSpec, EpisodeSpec

    meta = json.loads((Path(checkpoint) / "udvla.json").read_text())
    cfg = TrainConfig(**meta["policy"]["train_config"])
    fr = load_lerobot(data, cfg.cameras)
    eps = np.unique(fr.episode)
    hold = eps[-cfg.holdout_episodes:] if cfg.holdout_episodes else eps
    idx_all = np.nonzero(np.isin(fr.episode, hold))[0]
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(idx_all, size=min(samples, len(idx_all)), replace=False))
    seg_end = segments(fr)
    future = np.minimum(np.arange(len(seg_end)) + cfg.future_offset, seg_end - 1)
    spec = EpisodeSpec(suite="calvin", split="D_D", episode_id="report", index=0, task="", subtasks=(), seed=0)
    aspec = ActionSpec(dim=fr.action.shape[1], low=(-1.0,) * fr.action.shape[1], high=(1.0,) * fr.action.shape[1],
                       gripper_index=fr.action.shape[1] - 1)
    pol = UDVLAPolicy(checkpoint=checkpoint, steps=steps, seed=seed)
    pol.reset(spec, aspec)
    norm = pol.normalizer
    real_chunks = action_chunks(fr.action, seg_end, cfg.chunk)
    mean_chunk = real_chunks.mean(0)
    out = {"samples": len(idx), "holdout_episodes": [int(e) for e in hold], "steps": steps}
    err = {k: [] for k in ("pred", "copy_current", "vq_recon")}
    tok_acc, tok_acc_copy, act_err, act_err_mean, grip_acc = [], [], [], [], []
    rows = []
    lay = pol.layout
    for n, i in enumerate(idx):
        a = pol.act(_obs(fr, i, cfg.cameras))
        pred_codes = lay.codes_from_frame(pol.last_window.tolist())
        fut = pol.future_images()
        cam = cfg.cameras[0]
        g = cfg.grids[0]
        real_f = ((_to_tensor(fr.images[cam][future[i]][None], g)[0] + 1) / 2).permute(1, 2, 0).numpy()
        cur = ((_to_tensor(fr.images[cam][i][None], g)[0] + 1) / 2).permute(1, 2, 0).numpy()
        pred = fut[cam].astype(np.float64) / 255.0
        with torch.no_grad():
            real_codes = pol.vq.encode(_to_tensor(fr.images[cam][future[i]][None], g))[0]
            cur_codes = pol.vq.encode(_to_tensor(fr.images[cam][i][None], g))[0]
            recon = ((pol.vq.decode(real_codes[None])[0].clamp(-1, 1) + 1) / 2).permute(1, 2, 0).numpy()
        err["pred"].append(float(((pred - real_f) ** 2).mean()))
        err["copy_current"].append(float(((cur - real_f) ** 2).mean()))
        err["vq_recon"].append(float(((recon - real_f) ** 2).mean()))
        pc = np.array(pred_codes[0])
        tok_acc.append(float((pc == real_codes.reshape(-1).numpy()).mean()))
        tok_acc_copy.append(float((cur_codes.reshape(-1).numpy() == real_codes.reshape(-1).numpy()).mean()))
        real = real_chunks[i]
        act_err.append(float(np.abs(_n(norm, a) - _n(norm, real))[:, :-1].mean()))
        act_err_mean.append(float(np.abs(_n(norm, mean_chunk) - _n(norm, real))[:, :-1].mean()))
        grip_acc.append(float((np.sign(a[:, -1]) == np.sign(real[:, -1])).mean()))
        if n < 4:
            rows.append((cur, pred, real_f))
    out["future_mse"] = {k: float(np.mean(v)) for k, v in err.items()}
    out["future_code_accuracy"] = {"pred": float(np.mean(tok_acc)), "copy_current": float(np.mean(tok_acc_copy))}
    out["action_l1_normalised"] = {"pred": float(np.mean(act_err)), "mean_chunk": float(np.mean(act_err_mean))}
    out["gripper_sign_accuracy"] = float(np.mean(grip_acc))
    if png and rows:
        _save_png(rows, Path(png))
        out["png"] = png
    if not speed_calls:
        return out
    # decoding speed
    speed = {}
    obs = [_obs(fr, int(i), cfg.cameras) for i in idx[:speed_calls]]
    for dec in ("jd3p", "ar", "id", "jacobi"):
        kw = {"steps": steps} if dec == "jd3p" else {}
        if dec == "id":
            kw = {"image_steps": steps, "action_steps": max(1, steps // 2)}
        p = UDVLAPolicy(checkpoint=checkpoint, decoder=dec, seed=seed, **kw)
        p.reset(spec, aspec)
        p.act(obs[0])  # warm-up
        t0 = time.perf_counter()
        fw = 0
        for o in obs:
            p.act(o)
            fw += p.last_info["forwards"]
        dt = time.perf_counter() - t0
        speed[dec] = {"calls_per_s": len(obs) / dt, "forwards_per_call": fw / len(obs), **kw}
    out["decoding"] = speed
    out["threads"] = torch.get_num_threads()
    return out


def heldout_table(data: str, runs: list[str]) -> list[dict]:
    """Per run: success of the first subtask (and avg. chain length) with Wilson 95% intervals, on all its episodes
    and on those whose initial state is not in the dataset (``source_episode_id`` of meta/episodes)."""
    import pyarrow.parquet as pq

    from vla_bench.metrics import wilson

    seen = set(pq.read_table(Path(data) / "meta/episodes/chunk-000/file-000.parquet")
               .column("source_episode_id").to_pylist())
    rows = []
    for run in runs:
        last = {}
        for line in (Path(run) / "episodes.jsonl").read_text().splitlines():
            d = json.loads(line)
            last[d["episode_id"]] = d
        for name, eps in (("all", list(last.values())), ("unseen", [d for k, d in last.items() if k not in seen])):
            n = len(eps)
            k = sum(d["subtasks_completed"] >= 1 for d in eps)
            lo, hi = wilson(k, n) if n else (0.0, 0.0)
            rows.append({"run": Path(run).name, "episodes": name, "n": n, "first_subtask": k / n if n else None,
                         "ci95": [lo, hi], "avg_len": sum(d["subtasks_completed"] for d in eps) / n if n else None,
                         "errors": sum(d["error"] is not None for d in eps)})
    return rows


def _n(norm, a):
    return norm.normalize(np.asarray(a, dtype=np.float64))


def _save_png(rows, path: Path) -> None:
    """Rows of [current | predicted +k | real +k] at the model's resolution, 2 px gaps: a small file."""
    from PIL import Image

    h, w = rows[0][0].shape[:2]
    canvas = np.full((len(rows) * (h + 2), 3 * (w + 2), 3), 255, np.uint8)
    for r, imgs in enumerate(rows):
        for c, img in enumerate(imgs):
            canvas[r * (h + 2):r * (h + 2) + h, c * (w + 2):c * (w + 2) + w] = (np.clip(img, 0, 1) * 255).round()
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(canvas).save(path, optimize=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", help="measure this bundle on the dataset's held-out episodes")
    ap.add_argument("--runs", nargs="*", help="eval run folders: first-subtask success on all / unseen episodes")
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--speed-calls", type=int, default=6)
    ap.add_argument("--png")
    ap.add_argument("--out", help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    res = {}
    if args.runs:
        res["runs"] = heldout_table(args.data, args.runs)
    if args.checkpoint:
        res.update(evaluate_bundle(args.data, args.checkpoint, args.samples, args.steps, args.speed_calls, args.png))
    text = json.dumps(res, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


from vla_bench.adapters.floors import ConstantPolicy  # noqa: E402


class MidpointPolicy(ConstantPolicy):
    """``--policy constant --policy-arg stat=midpoint`` with the q01/q99 of a bundle's own normaliser: the action a
    failed FAST decode turns into (normalised zeros unnormalised; gripper closed, as the policy's binarisation makes
    it), every step. Needs no camera. Kept for runs (``vla-bench ablate``'s ``baseline:midpoint``) that name it;
    on a bundle's own dataset it is the same action as ``constant stat=midpoint data=DATASET``."""

    name = "udvla-midpoint"

    def __init__(self, checkpoint: str):
        from vla_bench.adapters.udvla.normalize import ActionNormalizer

        meta = json.loads((Path(checkpoint) / "udvla.json").read_text())
        norm = ActionNormalizer.from_dict(meta["normalizer"])
        self.q01, self.q99 = norm.q01, norm.q99
        self.lo, self.hi = norm.q01.copy(), norm.q99.copy()  # the gripper binarises to these
        self.action = self._constant(None, "midpoint")
