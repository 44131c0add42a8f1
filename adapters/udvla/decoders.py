"""The decoding-ablation baselines on the same model and window (spec section 5): autoregressive with KV
cache, Jacobi parallel decoding, and independent diffusion (images first, then actions).

AR and Jacobi are greedy (``temperature=0``, the default) with the decoding-space restriction; pre-filled
positions (BOI/EOI/BOA) are forced. With ``temperature > 0`` they sample by Gumbel-max with noise fixed per
window position (seeded by ``seed`` and the position), so Jacobi iterated to its fixed point still gives the AR
output. ``stop_at_eoa=False`` makes them fill the whole window (equal work for speed comparisons).

Per-call stats in ``info`` (the keys JD3P reports): ``temperature``, ``committed_per_step`` (AR: 1 per token;
Jacobi: per iteration, the block's tokens at its accepting iteration, else 0), ``eoa_step`` (the step that
committed the EOA), ``after_eoa_commits`` (tokens decided after it, discarded).
"""
from __future__ import annotations

import time

import torch

from vla_bench.adapters.udvla.backbone import crop_cache
from vla_bench.adapters.udvla.context import ACTION, FIXED, IMAGE, DecodeResult, PrefixContext, window_kinds
from vla_bench.adapters.udvla.jd3p import gumbel, jd3p_decode


def _position_noise(seed: int, j: int, n: int) -> torch.Tensor:
    """Gumbel noise of window position ``j`` (the same in AR and in every Jacobi iteration)."""
    return gumbel((n,), torch.Generator().manual_seed(int(seed) * 1_000_003 + int(j)), "cpu")


def _choose(ctx: PrefixContext, hidden: torch.Tensor, kind: int, positions, temperature: float = 0.0,
            seed: int = 0) -> torch.Tensor:
    """Ids for hidden rows [n, H] at window ``positions``: argmax at temperature 0, else Gumbel-max at it."""
    logits, ids = ctx.restricted_logits(hidden, IMAGE if kind == IMAGE else ACTION)
    if temperature > 0:
        noise = torch.stack([_position_noise(seed, j, logits.shape[-1]) for j in positions]).to(logits.device)
        logits = logits.float() / temperature + noise
    return ids[logits.argmax(-1)]


def _greedy(ctx: PrefixContext, hidden: torch.Tensor, kind: int, j: int = 0, temperature: float = 0.0,
            seed: int = 0) -> int:
    return int(_choose(ctx, hidden[None], kind, [j], temperature, seed)[0])


def _eoa_position(window: torch.Tensor, layout, eoa_at: int | None) -> int | None:
    """Window position of action slot ``eoa_at`` (1 = the slot right after BOA), or None."""
    if eoa_at is None:
        return None
    boa = int((window == layout.BOA).nonzero()[0])
    if not 1 <= eoa_at < len(window) - boa:
        raise ValueError(f"eoa_at={eoa_at} is outside the action window")
    return boa + eoa_at


@torch.no_grad()
def ar_decode(ctx: PrefixContext, window: torch.Tensor, stop_at_eoa: bool = True,
              eoa_at: int | None = None, temperature: float = 0.0, seed: int = 0) -> DecodeResult:
    """One token per forward, prefix and accepted tokens in the KV cache (ctx needs use_cache).

    ``eoa_at`` (benchmarks with random weights): the action slot where EOA is emitted, as a trained model
    would; the forward that predicts it still runs, so the work is that of a model stopping there."""
    if not ctx.use_cache:
        raise ValueError("ar_decode needs a PrefixContext with use_cache=True")
    t0, fw0, lay = time.perf_counter(), ctx.forwards, ctx.layout
    init = window.long().cpu()
    kinds = window_kinds(init, lay)
    out = torch.full_like(init, lay.MASK)
    hidden = ctx.last_hidden[0, 0]
    n = len(init)
    eoa_pos = _eoa_position(init, lay, eoa_at)
    committed, eoa_step, after = [], None, 0
    for j in range(len(init)):
        tok = int(init[j]) if kinds[j] == FIXED else _greedy(ctx, hidden, int(kinds[j]), j, temperature, seed)
        if j == eoa_pos:
            tok = lay.EOA
        out[j] = tok
        if kinds[j] != FIXED:
            committed.append(1)
            if eoa_step is not None:
                after += 1
            elif kinds[j] == ACTION and tok == lay.EOA:
                eoa_step = len(committed)
        if stop_at_eoa and kinds[j] == ACTION and tok == lay.EOA:
            n = j + 1
            break
        if j + 1 < len(init):
            ctx.extend(torch.tensor([tok]))
            hidden = ctx.next_hidden()
    return DecodeResult(out, n, ctx.forwards - fw0, time.perf_counter() - t0,
                        {"decoder": "ar", "temperature": float(temperature), "committed_per_step": committed,
                         "eoa_step": eoa_step, "after_eoa_commits": after})


@torch.no_grad()
def jacobi_decode(ctx: PrefixContext, window: torch.Tensor, block: int = 16, max_iter: int | None = 16,
                  seed: int = 0, stop_at_eoa: bool = True, eoa_at: int | None = None,
                  temperature: float = 0.0) -> DecodeResult:
    """PD-VLA style: guess a block, refine all of it in one causal forward until a fixed point, accept it.

    ``max_iter=None`` iterates every block to its fixed point (at most ``block`` iterations: after i
    iterations the first i+1 tokens are final), so the output is the greedy AR output. ``eoa_at``: as in
    ``ar_decode``. ``info["iterations"]``: Jacobi iterations per block."""
    if not ctx.use_cache:
        raise ValueError("jacobi_decode needs a PrefixContext with use_cache=True")
    t0, fw0, lay = time.perf_counter(), ctx.forwards, ctx.layout
    init = window.long().cpu()
    kinds = window_kinds(init, lay)
    g = torch.Generator().manual_seed(seed)
    out = torch.full_like(init, lay.MASK)
    L, pos, n_done = len(init), 0, len(init)
    eoa_pos = _eoa_position(init, lay, eoa_at)
    iterations, committed, eoa_step, after = [], [], None, 0
    first_hidden = ctx.last_hidden[0, 0]
    while pos < L:
        n = min(block, L - pos)
        kk = kinds[pos:pos + n]
        fixed = kk == FIXED
        first = int(init[pos]) if fixed[0] else _greedy(ctx, first_hidden, int(kk[0]), pos, temperature, seed)
        if pos == eoa_pos:
            first = lay.EOA
        seen = ctx.prefix.cpu()
        guess = seen[torch.randint(len(seen), (n,), generator=g)]  # guesses from tokens already present
        guess[0] = first
        guess[fixed] = init[pos:pos + n][fixed]
        if eoa_pos is not None and pos < eoa_pos < pos + n:
            guess[eoa_pos - pos] = lay.EOA
        cur, converged, it = guess, False, 0
        while max_iter is None or it < max_iter:
            it += 1
            h = ctx.predict(cur, keep=True)  # rows 1..n-1 predict window positions 1..n-1
            new = cur.clone()
            for kind in (IMAGE, ACTION):  # rows 1..n-1 of each kind, one LM-head call per kind
                idx = ((kk == kind) & ~fixed).nonzero()[:, 0]
                idx = idx[idx >= 1]
                if len(idx):
                    new[idx] = _choose(ctx, h[idx.to(h.device)], kind, (idx + pos).tolist(), temperature, seed).cpu()
            if eoa_pos is not None and pos < eoa_pos < pos + n:
                new[eoa_pos - pos] = lay.EOA
            if torch.equal(new, cur):
                converged = True
                break
            crop_cache(ctx.cache, ctx.P)
            cur = new
        iterations.append(it)
        ctx.extend(cur, already_cached=converged)
        first_hidden = ctx.next_hidden()
        out[pos:pos + n] = cur
        committed += [0] * (it - 1) + [int((~fixed).sum())]
        eoa = ((cur == lay.EOA) & (kk == ACTION)).nonzero()
        if eoa_step is None and len(eoa):
            eoa_step = len(committed)
            after += int((~fixed[int(eoa[0]) + 1:]).sum())
        elif eoa_step is not None:
            after += int((~fixed).sum())
        if stop_at_eoa and len(eoa):
            n_done = pos + int(eoa[0]) + 1
            out[n_done:] = lay.MASK
            break
        pos += n
    return DecodeResult(out, n_done, ctx.forwards - fw0, time.perf_counter() - t0,
                        {"decoder": "jacobi", "iterations": iterations, "temperature": float(temperature),
                         "committed_per_step": committed, "eoa_step": eoa_step, "after_eoa_commits": after})


@torch.no_grad()
def id_decode(ctx: PrefixContext, window: torch.Tensor, image_steps: int = 64, action_steps: int = 28,
              seed: int = 42, temperature: float = 1.0, variant: str = "paper",
              carry_temperature: bool | None = None, **knobs) -> DecodeResult:
    """Independent diffusion: denoise the image part alone, append it to the prefix, then the actions.

    Both phases draw from one generator seeded once, as the released two-stage decoder does. With
    ``carry_temperature`` (default for ``variant="released"``) the action phase starts from the image phase's
    final confidence-noise scale (the released loop anneals it to 0, so the actions are ranked by log p alone);
    without it the action phase restarts from ``noise`` (default 1.0). Released steps: 64 + 28 (CALVIN), 64 + 24
    (LIBERO). ``knobs``: ``schedule``, ``confidence``, ``noise`` for both phases and ``after_eoa`` for the action
    phase (default ``freeze``). ``temperature``: of the committed tokens, both phases. Stats: the two phases'
    ``committed_per_step`` joined, ``eoa_step`` counted from the first image step.
    """
    t0, fw0, lay = time.perf_counter(), ctx.forwards, ctx.layout
    window = window.long().cpu()
    carry = (variant == "released") if carry_temperature is None else bool(carry_temperature)
    boa = int((window == lay.BOA).nonzero()[0])
    g = torch.Generator(device=ctx.prefix.device).manual_seed(int(seed))
    knobs = {k: v for k, v in knobs.items() if v is not None}
    after_eoa = knobs.pop("after_eoa", "freeze")

    def _info(img, act, n_img):
        per = (img.info["committed_per_step"] if img else []) + act.info["committed_per_step"]
        e = act.info["eoa_step"]
        return {"decoder": "id", "image_steps": n_img, "action_steps": action_steps, "carry_temperature": carry,
                "temperature": float(temperature), "schedule": act.info["schedule"],
                "confidence": act.info["confidence"], "after_eoa": act.info["after_eoa"], "committed_per_step": per,
                "eoa_step": None if e is None else (img.forwards if img else 0) + e,
                "after_eoa_commits": act.info["after_eoa_commits"]}

    if boa == 0:  # an actions-only window (no visual chain of thought): only the action phase
        act = jd3p_decode(ctx, window, steps=action_steps, temperature=temperature, variant=variant,
                          after_eoa=after_eoa, generator=g, **knobs)
        return DecodeResult(act.window, act.positions, ctx.forwards - fw0, time.perf_counter() - t0,
                            _info(None, act, 0))
    img = jd3p_decode(ctx, window[:boa], steps=image_steps, temperature=temperature, variant=variant, generator=g,
                      **knobs)
    ctx.extend(img.window)
    act = jd3p_decode(ctx, window[boa:], steps=action_steps, temperature=temperature, variant=variant,
                      after_eoa=after_eoa, generator=g, tau0=img.info["tau"] if carry else None, **knobs)
    out = torch.cat([img.window, act.window])
    return DecodeResult(out, boa + act.positions, ctx.forwards - fw0, time.perf_counter() - t0,
                        _info(img, act, image_steps))
