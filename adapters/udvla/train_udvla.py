"""`vla-bench train udvla`: a small UD-VLA trained from a recorded LeRobot v3.0 dataset (vla-bench record).

Stages (each stored under OUT/prep/ once done, so a resumed run skips it):
  1. actions: q01/q99 normaliser (``ActionNormalizer.fit``) and a FAST tokenizer fitted on the normalised action
     chunks (``FastTokenizer.fit``);
  2. images: a ``TinyVQ`` (8x downsampling) trained on the dataset's frames, then every frame encoded once;
  3. the backbone (``Emu3ForCausalLM``, small config) trained on stage-(ii) sequences
     [BOS, instruction][current views][future views at +k][BOA, FAST tokens, EOA] with the paper's mask-predict
     objective (``training.batch_loss``: cosine mask ratio per window, shifted CE, omega on visual codes) under the
     hybrid (token-level) attention mask. AdamW, linear warmup + cosine decay, gradient clipping, a checkpoint
     every ``checkpoint_every`` steps (OUT/train_state.pt + the loadable bundle in OUT), resumed after a kill.

OUT is a bundle (``checkpoint.save_bundle``): ``--policy udvla --policy-arg checkpoint=OUT`` loads it.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vla_bench.types import VlaBenchError


@dataclass
class TrainConfig:
    seed: int = 0
    cameras: list[str] = field(default_factory=lambda: ["rgb_static", "rgb_gripper"])
    grids: list[int] = field(default_factory=lambda: [8, 4])  # code grid per camera (image side = grid * 8)
    chunk: int = 10                 # action chunk T (env steps per policy call)
    future_offset: int = 10         # the future frame is k steps ahead (within the subtask)
    fast_scale: float = 10.0
    fast_vocab: int = 256
    text_len: int = 48              # instruction budget (byte tokens)
    # image tokenizer
    vq_codebook: int = 256
    vq_channels: int = 32
    vq_embed: int = 8
    vq_steps: int = 600
    vq_batch: int = 64
    vq_lr: float = 2e-3
    # backbone
    hidden_size: int = 128
    layers: int = 4
    heads: int = 4
    kv_heads: int = 2
    intermediate_size: int = 384
    # optimisation
    steps: int = 3000
    batch_size: int = 16
    lr: float = 1e-3
    min_lr: float = 1e-5
    warmup: int = 100
    weight_decay: float = 0.1
    betas: list[float] = field(default_factory=lambda: [0.9, 0.95])
    grad_clip: float = 5.0
    omega: float = 0.5              # weight of visual-code targets
    fixbe: bool = True
    mask_rule: str = "token_level"  # the paper's hybrid attention
    checkpoint_every: int = 250
    threads: int = 0                # torch threads (0: leave as is)
    max_frames: int = 0             # use at most this many frames (0: all)
    holdout_episodes: int = 0       # the last N episodes are not trained on (train_report measures on them)
    visual_cot: bool = True         # False: no future image in the sequence (actions only; vla-bench ablate)

    @classmethod
    def from_yaml(cls, path: str | None, overrides: dict[str, Any] | None = None) -> TrainConfig:
        import yaml

        data = {}
        if path:
            data = yaml.safe_load(Path(path).read_text()) or {}
            if not isinstance(data, dict):
                raise VlaBenchError(f"train config {path}: expected a mapping of TrainConfig fields")
        data.update(overrides or {})
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise VlaBenchError(f"train config: unknown field(s) {', '.join(unknown)}; known: {', '.join(known)}")
        out = {}
        for k, v in data.items():
            default = getattr(cls(), k)
            if isinstance(default, bool):
                v = v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes")
            elif isinstance(default, (int, float)) and not isinstance(v, (list, dict)):
                v = type(default)(v)
            elif isinstance(default, list) and isinstance(v, str):
                v = [type(default[0])(x) for x in v.split(",")]
            out[k] = v
        cfg = cls(**out)
        if len(cfg.cameras) != len(cfg.grids):
            raise VlaBenchError("train config: cameras and grids must have the same length")
        return cfg

    def model_dict(self) -> dict:
        """The fields that shape the data and the model (a resume must match them)."""
        skip = {"steps", "checkpoint_every", "threads"}
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}
        for k in _ADDED_FIELDS:  # at their defaults they change nothing: OUT folders trained before them resume
            if d.get(k) == getattr(TrainConfig, k):
                d.pop(k, None)
        return d


_ADDED_FIELDS = ("visual_cot",)  # fields added after checkpoints existed (omitted from model_dict at defaults)


# ---------------------------------------------------------------------------------------------- data


@dataclass
class Frames:
    images: dict[str, np.ndarray]   # camera -> uint8 (N, H, W, 3)
    state: np.ndarray
    action: np.ndarray
    episode: np.ndarray
    subtask: np.ndarray
    instruction: list[str]          # per frame
    fps: float


def load_lerobot(root, cameras: list[str]) -> Frames:
    """Frames of a LeRobot v3.0 dataset (single data file and one video file per camera, as record writes)."""
    import imageio.v3 as iio
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise VlaBenchError(f"{root} is not a LeRobot dataset (no meta/info.json); record one with vla-bench record")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise VlaBenchError(f"{root}: codebase_version {info.get('codebase_version')!r}, expected 'v3.0'")
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))]
    import pyarrow as pa

    t = pa.concat_tables(tables).to_pydict()
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    names = {int(i): str(task) for task, i in zip(tasks.index, tasks["task_index"])}
    images = {}
    for c in cameras:
        key = f"observation.images.{c}"
        if key not in info["features"]:
            raise VlaBenchError(f"{root}: no camera {c!r} (features: {', '.join(info['features'])})")
        files = sorted((root / "videos" / key).glob("chunk-*/file-*.mp4"))
        images[c] = np.concatenate([iio.imread(f) for f in files])
        if len(images[c]) != len(t["index"]):
            raise VlaBenchError(f"{root}: video {key} has {len(images[c])} frames, the data {len(t['index'])}")
    sub = np.asarray(t.get("subtask_position", t.get("subtask_index", [0] * len(t["index"]))))  # chain position
    return Frames(images=images, state=np.asarray(t["observation.state"], np.float32),
                  action=np.asarray(t["action"], np.float32), episode=np.asarray(t["episode_index"]),
                  subtask=sub, instruction=[names[i] for i in t["task_index"]], fps=float(info["fps"]))


def segments(fr: Frames) -> np.ndarray:
    """For every frame, the (exclusive) end index of its segment (same episode and subtask, contiguous)."""
    n = len(fr.episode)
    end = np.empty(n, dtype=np.int64)
    j = n
    for i in range(n - 1, -1, -1):
        if i == n - 1 or fr.episode[i + 1] != fr.episode[i] or fr.subtask[i + 1] != fr.subtask[i]:
            j = i + 1
        end[i] = j
    return end


def action_chunks(actions: np.ndarray, seg_end: np.ndarray, T: int) -> np.ndarray:
    """(N, T, D): actions i..i+T-1 within the segment, padded with the segment's last action."""
    idx = np.minimum(np.arange(len(actions))[:, None] + np.arange(T)[None], seg_end[:, None] - 1)
    return actions[idx]


# ---------------------------------------------------------------------------------------------- stages


def _atomic_save(obj, path: Path) -> None:
    from vla_bench.fileio import atomic_write

    atomic_write(path, lambda f: torch.save(obj, f))


def fit_vq(cfg: TrainConfig, images: dict[str, np.ndarray], log=print):
    """TinyVQ on frames of every camera at its grid's size; dead codes are re-seeded from encoder outputs."""
    from vla_bench.adapters.udvla.vq import TinyVQ

    torch.manual_seed(cfg.seed)
    vq = TinyVQ(cfg.vq_codebook, cfg.vq_channels, cfg.vq_embed)
    xs = [_to_tensor(images[c], g) for c, g in zip(cfg.cameras, cfg.grids)]
    opt = torch.optim.Adam(vq.parameters(), lr=cfg.vq_lr)
    g = torch.Generator().manual_seed(cfg.seed)
    losses = []
    vq.train()
    for step in range(cfg.vq_steps):
        loss = 0.0
        for x in xs:
            batch = x[torch.randint(len(x), (min(cfg.vq_batch, len(x)),), generator=g)]
            loss = loss + vq.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if step % 100 == 99 and step < cfg.vq_steps - 100:
            with torch.no_grad():  # re-seed unused codes from random encoder outputs
                z = torch.cat([vq.enc(x[torch.randint(len(x), (64,), generator=g)]).permute(0, 2, 3, 1)
                               .reshape(-1, cfg.vq_embed) for x in xs])
                used = torch.zeros(cfg.vq_codebook, dtype=torch.bool)
                used[vq._nearest(vq.enc(xs[0][:256])).unique()] = True
                dead = (~used).nonzero().flatten()
                if len(dead):
                    vq.codebook.weight[dead] = z[torch.randint(len(z), (len(dead),), generator=g)]
    vq.eval()
    log(f"vq: {cfg.vq_steps} steps, loss {losses[0]:.4f} -> {np.mean(losses[-20:]):.4f}")
    return vq, losses


def _to_tensor(frames: np.ndarray, grid: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float [N, 3, grid*8, grid*8] in [-1, 1] (UD-VLA's bicubic preprocessing)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    size = (grid * 8, grid * 8)
    if tuple(x.shape[-2:]) != size:
        x = torch.nn.functional.interpolate(x, size=size, mode="bicubic", antialias=True, align_corners=False)
    return (x.clamp(0, 1) - 0.5) / 0.5


@torch.no_grad()
def encode_all(vq, cfg: TrainConfig, images: dict[str, np.ndarray]) -> list[np.ndarray]:
    out = []
    for c, gsz in zip(cfg.cameras, cfg.grids):
        x = _to_tensor(images[c], gsz)
        out.append(torch.cat([vq.encode(x[i:i + 512]) for i in range(0, len(x), 512)]).reshape(len(x), -1).numpy())
    return out


def prepare(cfg: TrainConfig, data: str, out: Path, log=print) -> dict[str, Any]:
    """Stages 1-2 (cached in OUT/prep): normaliser, FAST tokenizer, VQ, codes, FAST tokens, layout."""
    from safetensors.torch import load_file, save_file
    from vla_bench.adapters.udvla.fast import FastTokenizer
    from vla_bench.adapters.udvla.layout import ByteTextTokenizer, TokenLayout
    from vla_bench.adapters.udvla.normalize import ActionNormalizer
    from vla_bench.adapters.udvla.vq import TinyVQ

    prep = out / "prep"
    fr = load_lerobot(data, cfg.cameras)
    if cfg.max_frames and len(fr.episode) > cfg.max_frames:
        keep = slice(0, cfg.max_frames)
        fr = Frames({c: v[keep] for c, v in fr.images.items()}, fr.state[keep], fr.action[keep], fr.episode[keep],
                    fr.subtask[keep], fr.instruction[keep], fr.fps)
    seg_end = segments(fr)
    done = prep / "done.json"
    if done.exists():
        norm = ActionNormalizer.load(prep / "normalizer.json")
        fast = FastTokenizer.load(prep / "fast")
        meta = json.loads(done.read_text())
        vq = TinyVQ(cfg.vq_codebook, cfg.vq_channels, cfg.vq_embed)
        vq.load_state_dict(load_file(str(prep / "vq.safetensors")))
        vq.eval()
        z = np.load(prep / "codes.npz", allow_pickle=False)
        codes = [z[f"codes{i}"] for i in range(len(cfg.cameras))]
        log(f"prep: reusing {prep} ({len(fr.episode)} frames)")
    else:
        t0 = time.time()
        norm = ActionNormalizer.fit(fr.action)
        chunks = action_chunks(norm.normalize(fr.action), seg_end, cfg.chunk)
        fast = FastTokenizer.fit(list(chunks), scale=cfg.fast_scale, vocab_size=cfg.fast_vocab,
                                 time_horizon=cfg.chunk, action_dim=fr.action.shape[1])
        vq, vq_losses = fit_vq(cfg, fr.images, log)
        codes = encode_all(vq, cfg, fr.images)
        prep.mkdir(parents=True, exist_ok=True)
        norm.save(prep / "normalizer.json")
        fast.save(prep / "fast")
        save_file({k: v.contiguous() for k, v in vq.state_dict().items()}, str(prep / "vq.safetensors"))
        np.savez(prep / "codes.npz", **{f"codes{i}": c for i, c in enumerate(codes)})
        used = [len(np.unique(c)) for c in codes]
        meta = {"frames": len(fr.episode), "vq_loss": vq_losses[-1], "codes_used": used, "seconds": time.time() - t0}
        done.write_text(json.dumps(meta))
        log(f"prep: normaliser + FAST ({fast.vocab_size}) + VQ in {meta['seconds']:.0f}s, codes used {used}")
    chunks = action_chunks(norm.normalize(fr.action), seg_end, cfg.chunk)
    tokens = [fast.encode(c) for c in chunks]
    max_tok = max(len(t) for t in tokens)
    views = tuple((("static", "gripper")[i] if i < 2 else f"view{i}", g, g) for i, g in enumerate(cfg.grids))
    layout = TokenLayout(base=256 + cfg.fast_vocab, codebook=cfg.vq_codebook, views=views, action_len=max_tok + 4,
                         fast_vocab=cfg.fast_vocab, text_len=cfg.text_len, future_image=bool(cfg.visual_cot))
    text = ByteTextTokenizer()
    instr = {s: text.encode(s, max_len=cfg.text_len) for s in set(fr.instruction)}
    future = np.minimum(np.arange(len(seg_end)) + cfg.future_offset, seg_end - 1)
    n_train = len(seg_end)
    if cfg.holdout_episodes:
        eps = np.unique(fr.episode)
        if cfg.holdout_episodes >= len(eps):
            raise VlaBenchError(f"holdout_episodes={cfg.holdout_episodes} leaves no episode to train on ({len(eps)})")
        n_train = int(np.searchsorted(fr.episode, eps[-cfg.holdout_episodes]))
    return {"n_train": n_train, "frames": fr, "seg_end": seg_end, "future": future, "normalizer": norm,
            "fast": fast, "vq": vq, "training_data": training_data(data, cfg, log),
            "codes": codes, "tokens": tokens, "layout": layout, "text": [instr[s] for s in fr.instruction],
            "max_tokens": max_tok}


def training_data(data: str, cfg: TrainConfig, log=print) -> dict[str, Any] | None:
    """What the checkpoint records about its data: the dataset's source (suite, split, protocol fingerprint and
    the official ``episode_ids`` it holds, from meta/info.json), so that ``vla-bench eval`` can refuse them.
    Every episode of the dataset counts, the held-out ones too (the normaliser, FAST and VQ saw them)."""
    from vla_bench.record import dataset_source

    src = dataset_source(data)
    if src is None:
        log(f"train: {data} records no episode ids (recorded before they were kept, or elsewhere): the checkpoint "
            "cannot say which episodes it was trained on")
        return None
    src["dataset"] = str(Path(data).resolve())
    if cfg.holdout_episodes:
        src["backbone_holdout_ids"] = src["episode_ids"][-cfg.holdout_episodes:]
    return src


def make_samples(p: dict, idx) -> list:
    from vla_bench.adapters.udvla.training import stage2_sample

    lay, codes = p["layout"], p["codes"]
    return [stage2_sample(lay, p["text"][i], [c[i].tolist() for c in codes],
                          [c[p["future"][i]].tolist() for c in codes] if lay.future_image else None,
                          p["tokens"][i]) for i in idx]


# ---------------------------------------------------------------------------------------------- training


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to lr, then cosine decay to min_lr at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t))


def save_checkpoint(out: Path, backbone, p: dict, cfg: TrainConfig, step: int, losses: list[float]) -> None:
    from vla_bench.adapters.udvla.checkpoint import save_bundle

    tmp = out / ".bundle.tmp"
    save_bundle(tmp, backbone, policy={"chunk": cfg.chunk, "trained_steps": step,
                                       "train_config": dataclasses.asdict(cfg),
                                       "training_data": p.get("training_data")},
                normalizer=p["normalizer"], fast=p["fast"], vq=p["vq"])
    for f in ("model.safetensors", "vq.safetensors"):
        os.replace(tmp / f, out / f)
    import shutil

    shutil.rmtree(out / "fast", ignore_errors=True)
    os.replace(tmp / "fast", out / "fast")
    os.replace(tmp / "udvla.json", out / "udvla.json")  # last: the bundle is complete once this exists
    shutil.rmtree(tmp, ignore_errors=True)
    plot_losses(losses, out / "loss.png")


def plot_losses(losses: list[float], path: Path) -> None:
    if not losses:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    x = np.arange(1, len(losses) + 1)
    ax.plot(x, losses, lw=0.5, alpha=0.4, label="step")
    w = max(1, len(losses) // 50)
    if len(losses) >= w:
        ax.plot(x[w - 1:], np.convolve(losses, np.ones(w) / w, mode="valid"), lw=1.5, label=f"mean of {w}")
    ax.set_xlabel("step")
    ax.set_ylabel("mask-predict loss")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(cfg: TrainConfig, data: str, out, progress: bool = True, log=print) -> dict[str, Any]:
    """Train (or resume) into ``out``; returns a summary dict (also OUT/train_summary.json)."""
    from vla_bench.adapters.udvla.backbone import Backbone, build_lm, text_config
    from vla_bench.adapters.udvla.training import batch_loss

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg_path = out / "train_config.json"
    if cfg_path.exists() and (out / "train_state.pt").exists():  # before the first checkpoint: start afresh
        old = json.loads(cfg_path.read_text())
        if old != cfg.model_dict():
            diff = sorted(k for k in set(old) | set(cfg.model_dict()) if old.get(k) != cfg.model_dict().get(k))
            raise VlaBenchError(f"{out} was trained with another config (differs in {', '.join(diff)}); "
                                "use a new --out or the same config")
    else:
        cfg_path.write_text(json.dumps(cfg.model_dict(), indent=1))
    t_start = time.time()
    p = prepare(cfg, data, out, log)
    lay = p["layout"]
    tcfg = text_config(lay, hidden_size=cfg.hidden_size, intermediate_size=cfg.intermediate_size,
                       num_hidden_layers=cfg.layers, num_attention_heads=cfg.heads, num_key_value_heads=cfg.kv_heads,
                       max_position_embeddings=1024, rope_theta=10000.0)
    lm = build_lm(tcfg, seed=cfg.seed)
    backbone = Backbone(lm, lay)
    decay = [q for n, q in lm.named_parameters() if q.dim() >= 2 and "embed" not in n]
    no_decay = [q for n, q in lm.named_parameters() if not (q.dim() >= 2 and "embed" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=tuple(cfg.betas), eps=1e-6)
    step, losses = 0, []
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    state_path = out / "train_state.pt"
    if state_path.exists():
        st = torch.load(state_path, weights_only=False)
        lm.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        step, losses = int(st["step"]), list(st["losses"])
        gen.set_state(st["generator"])
        rng.bit_generator.state = st["rng"]
        log(f"train: resuming at step {step}")
    n = p["n_train"]
    seq_len = len(make_samples(p, [0])[0].ids)
    log(f"train: {n} frames, {sum(q.numel() for q in lm.parameters()) / 1e6:.2f}M parameters, sequence ~{seq_len} "
        f"tokens (gen window {lay.gen_len}), FAST tokens per chunk <= {p['max_tokens']}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="udvla", unit="step", dynamic_ncols=True)
    lm.train()
    t_loop = time.time()
    steps_at_start = step
    while step < cfg.steps:
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        idx = rng.integers(0, n, cfg.batch_size)
        loss = batch_loss(backbone, make_samples(p, idx), gen, rule=cfg.mask_rule, omega=cfg.omega,
                          fixbe=cfg.fixbe, stage=2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(lm.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        losses.append(loss.item())
        if bar:
            bar.set_postfix(loss=f"{losses[-1]:.3f}", lr=f"{lr_at(step - 1, cfg):.1e}", gnorm=f"{float(gnorm):.2f}")
            bar.update(1)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            lm.eval()
            save_checkpoint(out, backbone, p, cfg, step, losses)
            _atomic_save({"model": lm.state_dict(), "optimizer": opt.state_dict(), "step": step, "losses": losses,
                          "generator": gen.get_state(), "rng": rng.bit_generator.state}, state_path)
            lm.train()
    if bar:
        bar.close()
    lm.eval()
    if not (out / "udvla.json").exists():
        save_checkpoint(out, backbone, p, cfg, step, losses)
    loop_s = time.time() - t_loop
    summary = {"steps": step, "frames": n, "parameters": sum(q.numel() for q in lm.parameters()),
               "loss_first50": float(np.mean(losses[:50])) if losses else None,
               "loss_last50": float(np.mean(losses[-50:])) if losses else None,
               "seconds_total_this_session": time.time() - t_start,
               "seconds_per_step": loop_s / max(1, step - steps_at_start), "sequence_tokens": seq_len,
               "gen_window": lay.gen_len, "max_fast_tokens": p["max_tokens"]}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1))
    log(f"train: done, {step} steps, loss {summary['loss_first50']} -> {summary['loss_last50']}; checkpoint {out}")
    return summary


def cmd_train(args) -> int:
    from vla_bench.registry import parse_options

    cfg = TrainConfig.from_yaml(args.config, parse_options(args.set, "--set"))
    train(cfg, args.data, args.out, progress=not args.no_progress, log=lambda m: print(m, file=sys.stderr))
    return 0
