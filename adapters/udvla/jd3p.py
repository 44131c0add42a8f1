"""JD3P: joint discrete denoising of the future-image and action window (spec section 4).

``variant="paper"``: all unknown positions start as MASK (BOI/EOI/BOA pre-filled); at step k of T the
mask ratio is rho_k = cos(pi/2 * k/(T+1)) (the paper's rho_t, t = T+1-k); confidence = max probability
at each masked position; the top (1-rho_k)|M_k| are revealed by tempered Gumbel-max sampling (the last
step reveals the rest); once an EOA is committed, later action positions are fixed to MASK.
``variant="released"``: the released loop (sample every masked position, confidence = log p(sampled) +
annealed Gumbel noise, keep floor(L cos(pi/2 k/T)) masked, output = last samples, 72 steps).
"""
from __future__ import annotations

import math
import time

import torch

from vla_bench.adapters.udvla.context import ACTION, FIXED, IMAGE, DecodeResult, PrefixContext, first_eoa, window_kinds

FMAX = torch.finfo(torch.float32).max


def paper_reveal_count(k: int, T: int, n_masked: int) -> int:
    """Tokens revealed at step k (1-based) of T with n_masked masked positions (paper schedule)."""
    if n_masked <= 0:
        return 0
    if k >= T:
        return n_masked
    rho = math.cos(math.pi / 2 * k / (T + 1))
    return int(min(n_masked, max(1, round((1 - rho) * n_masked))))


def released_keep_masked(k: int, T: int, L: int, n_masked: int) -> int:
    """Positions left masked after step k in the released code: floor(L cos(pi/2 k/T)) in [1, |M|-1]."""
    if n_masked <= 1:
        return 0
    m = math.floor(L * math.cos(math.pi / 2 * k / T))
    return max(1, min(m, n_masked - 1))


def released_taus(T: int) -> list[float]:
    """tau_k = tau_{k-1} (1 - k/T), tau_0 = 1 (the confidence-noise scale at each step)."""
    taus, tau = [], 1.0
    for k in range(1, T + 1):
        tau *= 1 - k / T
        taus.append(tau)
    return taus


def gumbel(shape, generator: torch.Generator, device) -> torch.Tensor:
    u = torch.rand(shape, generator=generator, device=device).clamp_(1e-20, 1 - 1e-7)
    return -torch.log(-torch.log(u))


def _by_kind(ctx: PrefixContext, hidden: torch.Tensor, kinds: torch.Tensor, positions: torch.Tensor):
    """Yield (kind, positions of that kind, restricted logits, their ids)."""
    for kind in (IMAGE, ACTION):
        pos = positions[kinds[positions] == kind]
        if len(pos):
            logits, ids = ctx.restricted_logits(hidden[pos], kind)
            yield kind, pos, logits, ids


def _fix_after_eoa(gen: torch.Tensor, kinds: torch.Tensor, frozen: torch.Tensor, mask_id: int, eoa_id: int) -> None:
    hit = ((gen == eoa_id) & (kinds == ACTION)).nonzero()
    if len(hit):
        after = torch.zeros_like(frozen)
        after[int(hit[0]) + 1:] = True
        after &= kinds != FIXED
        gen[after] = mask_id
        frozen |= after


@torch.no_grad()
def jd3p_decode(ctx: PrefixContext, window: torch.Tensor, steps: int = 16, seed: int = 42,
                temperature: float = 1.0, variant: str = "paper", eoa_freeze: bool | None = None) -> DecodeResult:
    """Denoise ``window`` (init gen window with MASK at unknown positions) after ``ctx``'s prefix."""
    if variant not in ("paper", "released"):
        raise ValueError(f"JD3P variant must be 'paper' or 'released', got {variant!r}")
    t0 = time.perf_counter()
    lay = ctx.layout
    gen = window.to(ctx.prefix.device).long().clone()
    kinds = window_kinds(gen, lay)
    frozen = torch.zeros_like(gen, dtype=torch.bool)
    g = torch.Generator(device=gen.device).manual_seed(int(seed))
    fw0 = ctx.forwards
    if variant == "paper":
        eoa_freeze = True if eoa_freeze is None else eoa_freeze
        for k in range(1, steps + 1):
            masked = ((gen == lay.MASK) & (kinds != FIXED) & ~frozen).nonzero()[:, 0]
            if not len(masked):
                break
            hidden = ctx.predict(gen)
            conf, rows = [], []
            for _, pos, logits, ids in _by_kind(ctx, hidden, kinds, masked):
                conf.append(torch.softmax(logits, -1).max(-1).values)
                rows.append((pos, logits, ids))
            conf = torch.cat(conf)
            order = torch.cat([r[0] for r in rows])
            n = paper_reveal_count(k, steps, len(order))
            chosen = torch.zeros_like(frozen)
            chosen[order[torch.topk(conf, n).indices]] = True
            for pos, logits, ids in rows:
                sel = chosen[pos].nonzero()[:, 0]
                if not len(sel):
                    continue
                lg = logits[sel]
                if temperature > 0:
                    lg = lg / temperature + gumbel(lg.shape, g, gen.device)
                gen[pos[sel]] = ids[lg.argmax(-1)]
            if eoa_freeze:
                _fix_after_eoa(gen, kinds, frozen, lay.MASK, lay.EOA)
        out = gen
    else:
        eoa_freeze = False if eoa_freeze is None else eoa_freeze
        L, tau, out = len(gen), 1.0, gen.clone()
        for k in range(1, steps + 1):
            inp = gen.clone()
            e = first_eoa(gen, lay)
            if e is not None and e < L - 1:  # the released slice masks everything when e = L-1
                inp[e + 1:] = lay.MASK
            if eoa_freeze:
                _fix_after_eoa(gen, kinds, frozen, lay.MASK, lay.EOA)
            masked = ((gen == lay.MASK) & (kinds != FIXED) & ~frozen).nonzero()[:, 0]
            if not len(masked):
                break
            hidden = ctx.predict(inp)
            sampled = gen.clone()
            p_sel = torch.full((L,), FMAX, device=gen.device)
            for _, pos, logits, ids in _by_kind(ctx, hidden, kinds, masked):
                probs = torch.softmax(logits, -1)
                pick = torch.multinomial(probs, 1, generator=g)
                sampled[pos] = ids[pick[:, 0]]
                p_sel[pos] = probs.gather(1, pick)[:, 0]
            tau *= 1 - k / steps
            conf = torch.log(p_sel.clamp(min=1e-20)) + tau * gumbel((L,), g, gen.device)
            m = released_keep_masked(k, steps, L, len(masked))
            if m > 0:
                thr = torch.sort(conf).values[m]
                gen = torch.where(conf < thr, torch.full_like(sampled, lay.MASK), sampled)
            else:
                gen = sampled
            out = sampled
        out = out.clone()
        e = first_eoa(out, lay)
        if e is not None:
            out[e + 1:][kinds[e + 1:] != FIXED] = lay.MASK
    e = first_eoa(out, lay)
    return DecodeResult(window=out.cpu(), positions=len(out) if e is None else e + 1,
                        forwards=ctx.forwards - fw0, seconds=time.perf_counter() - t0,
                        info={"variant": variant, "steps": steps})
