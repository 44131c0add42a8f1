"""The decoding-ablation baselines on the same model and window (spec section 5): autoregressive with KV
cache, Jacobi parallel decoding, and independent diffusion (images first, then actions).

AR and Jacobi are greedy with the decoding-space restriction; pre-filled positions (BOI/EOI/BOA) are
forced. ``stop_at_eoa=False`` makes them fill the whole window (equal work for speed comparisons).
"""
from __future__ import annotations

import time

import torch

from vla_bench.adapters.udvla.backbone import crop_cache
from vla_bench.adapters.udvla.context import ACTION, FIXED, IMAGE, DecodeResult, PrefixContext, window_kinds
from vla_bench.adapters.udvla.jd3p import jd3p_decode


def _greedy(ctx: PrefixContext, hidden: torch.Tensor, kind: int) -> int:
    logits, ids = ctx.restricted_logits(hidden[None], IMAGE if kind == IMAGE else ACTION)
    return int(ids[logits[0].argmax()])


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
              eoa_at: int | None = None) -> DecodeResult:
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
    for j in range(len(init)):
        tok = int(init[j]) if kinds[j] == FIXED else _greedy(ctx, hidden, int(kinds[j]))
        if j == eoa_pos:
            tok = lay.EOA
        out[j] = tok
        if stop_at_eoa and kinds[j] == ACTION and tok == lay.EOA:
            n = j + 1
            break
        if j + 1 < len(init):
            ctx.extend(torch.tensor([tok]))
            hidden = ctx.next_hidden()
    return DecodeResult(out, n, ctx.forwards - fw0, time.perf_counter() - t0, {"decoder": "ar"})


@torch.no_grad()
def jacobi_decode(ctx: PrefixContext, window: torch.Tensor, block: int = 16, max_iter: int | None = 16,
                  seed: int = 0, stop_at_eoa: bool = True, eoa_at: int | None = None) -> DecodeResult:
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
    iterations = []
    first_hidden = ctx.last_hidden[0, 0]
    while pos < L:
        n = min(block, L - pos)
        kk = kinds[pos:pos + n]
        fixed = kk == FIXED
        first = int(init[pos]) if fixed[0] else _greedy(ctx, first_hidden, int(kk[0]))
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
                    logits, ids = ctx.restricted_logits(h[idx.to(h.device)], kind)
                    new[idx] = ids[logits.argmax(-1)].cpu()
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
        if stop_at_eoa:
            eoa = ((cur == lay.EOA) & (kk == ACTION)).nonzero()
            if len(eoa):
                n_done = pos + int(eoa[0]) + 1
                out[n_done:] = lay.MASK
                break
        pos += n
    return DecodeResult(out, n_done, ctx.forwards - fw0, time.perf_counter() - t0,
                        {"decoder": "jacobi", "iterations": iterations})


@torch.no_grad()
def id_decode(ctx: PrefixContext, window: torch.Tensor, image_steps: int = 64, action_steps: int = 28,
              seed: int = 42, temperature: float = 1.0, variant: str = "paper",
              carry_temperature: bool | None = None) -> DecodeResult:
    """Independent diffusion: denoise the image part alone, append it to the prefix, then the actions.

    Both phases draw from one generator seeded once, as the released two-stage decoder does. With
    ``carry_temperature`` (default for ``variant="released"``) the action phase starts from the image phase's
    final confidence-noise scale (the released loop anneals it to 0, so the actions are ranked by log p alone);
    without it the action phase restarts from ``temperature``. Released steps: 64 + 28 (CALVIN), 64 + 24 (LIBERO).
    """
    t0, fw0, lay = time.perf_counter(), ctx.forwards, ctx.layout
    window = window.long().cpu()
    carry = (variant == "released") if carry_temperature is None else bool(carry_temperature)
    boa = int((window == lay.BOA).nonzero()[0])
    g = torch.Generator(device=ctx.prefix.device).manual_seed(int(seed))
    if boa == 0:  # an actions-only window (no visual chain of thought): only the action phase
        act = jd3p_decode(ctx, window, steps=action_steps, temperature=temperature, variant=variant,
                          eoa_freeze=True, generator=g)
        return DecodeResult(act.window, act.positions, ctx.forwards - fw0, time.perf_counter() - t0,
                            {"decoder": "id", "image_steps": 0, "action_steps": action_steps,
                             "carry_temperature": carry})
    img = jd3p_decode(ctx, window[:boa], steps=image_steps, temperature=temperature, variant=variant, generator=g)
    ctx.extend(img.window)
    act = jd3p_decode(ctx, window[boa:], steps=action_steps, temperature=temperature, variant=variant,
                      eoa_freeze=True, generator=g, tau0=img.info["tau"] if carry else None)
    out = torch.cat([img.window, act.window])
    return DecodeResult(out, boa + act.positions, ctx.forwards - fw0, time.perf_counter() - t0,
                        {"decoder": "id", "image_steps": image_steps, "action_steps": action_steps,
                         "carry_temperature": carry})
