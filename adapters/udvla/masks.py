"""Attention masks for UD-VLA sequences (spec section 2).

Rules (all return bool ``allowed[B, L, P+L]`` for a segment of L new tokens after P cached ones; every
cached column is visible):
- ``token_level`` (default): the paper's hybrid mask. Levels: PAD -1, text 0 (causal), current image 1,
  future image 2, action window 3 (each bidirectional inside); a block sees earlier blocks only.
- ``released``: what the released code builds from the ids alone (one bidirectional span from the first
  BOI through EOA; text and post-EOA tokens causal; PAD keys blocked).
- ``causal``: lower-triangular, PAD keys blocked.
- ``bidirectional``: the prefix as in ``token_level`` (text causal, current image one bidirectional block),
  and everything generated after it (future image + action window) one bidirectional block that sees the
  prefix (the paper's "Bidirectional" row of its attention ablation). The prefix never sees the generated
  block, so prefix KV caching stays exact.
``additive`` turns a bool mask into the [B, 1, L, P+L] bias the Emu3 layers add to their scores.
"""
from __future__ import annotations

import torch

from vla_bench.adapters.udvla.layout import TokenLayout
from vla_bench.types import VlaBenchError

RULES = ("token_level", "released", "causal", "bidirectional")


def token_levels(ids: torch.Tensor, layout: TokenLayout, n_views: int | None = None) -> torch.Tensor:
    """Per-token level for whole sequences [B, N] that start with the text.

    Text before the first BOI is 0; image frame f (``n_views`` consecutive BOI..EOI views) is 1+f; the
    action window, from BOA to the end, is one level above the last frame; PAD is -1.
    """
    ids = torch.as_tensor(ids)
    squeeze = ids.dim() == 1
    ids = ids[None] if squeeze else ids
    n_views = n_views or len(layout.views)
    boi_count = torch.cumsum((ids == layout.BOI).long(), dim=1)
    frame_level = torch.where(boi_count > 0, 1 + (boi_count - 1) // n_views, torch.zeros_like(boi_count))
    after_boa = torch.cumsum((ids == layout.BOA).long(), dim=1) > 0
    last_frame = frame_level.max(dim=1, keepdim=True).values
    levels = torch.where(after_boa, last_frame + 1, frame_level)
    levels = torch.where(ids == layout.PAD, torch.full_like(levels, -1), levels)
    return levels[0] if squeeze else levels


def bidirectional_levels(levels: torch.Tensor) -> torch.Tensor:
    """``token_levels`` with every level above the current frame (future frames, the action window) merged
    into one generated block (level 2); text 0, the current frame 1 and PAD -1 are kept."""
    levels = torch.as_tensor(levels)
    return torch.where(levels >= 2, torch.full_like(levels, 2), levels)


def _block_ids(values: torch.Tensor) -> torch.Tensor:
    """1-based running count of positions where ``values`` changes (position 0 starts a block)."""
    change = torch.ones_like(values, dtype=torch.long)
    change[:, 1:] = (values[:, 1:] != values[:, :-1]).long()
    return torch.cumsum(change, dim=1)


def _with_past(allowed: torch.Tensor, past_len: int) -> torch.Tensor:
    if past_len <= 0:
        return allowed
    B, L, _ = allowed.shape
    return torch.cat([torch.ones(B, L, past_len, dtype=torch.bool, device=allowed.device), allowed], dim=2)


def token_level_allowed(levels: torch.Tensor, past_len: int = 0) -> torch.Tensor:
    levels = torch.as_tensor(levels)
    levels = levels[None] if levels.dim() == 1 else levels
    L = levels.shape[1]
    blk = _block_ids(levels)
    q_blk, k_blk = blk[:, :, None], blk[:, None, :]
    idx = torch.arange(L, device=levels.device)
    later = idx[None, None, :] > idx[None, :, None]
    same = q_blk == k_blk
    text_q = (levels == 0)[:, :, None]
    allowed = (k_blk <= q_blk) & ~(same & text_q & later) & (levels != -1)[:, None, :]
    return _with_past(allowed, past_len)


def released_allowed(ids: torch.Tensor, layout: TokenLayout, past_len: int = 0) -> torch.Tensor:
    ids = torch.as_tensor(ids)
    ids = ids[None] if ids.dim() == 1 else ids
    L = ids.shape[1]
    opn = (ids == layout.BOI) | (ids == layout.BOA)
    cls = (ids == layout.EOI) | (ids == layout.EOA)
    level = (torch.cumsum(opn.long(), 1) - torch.cumsum(cls.long(), 1)).clamp(min=0)
    span = (level > 0) | opn | cls
    blk = _block_ids(span.long())
    idx = torch.arange(L, device=ids.device)
    causal = idx[None, None, :] <= idx[None, :, None]
    allowed = (blk[:, None, :] <= blk[:, :, None]) & (span[:, :, None] | causal) & (ids != layout.PAD)[:, None, :]
    return _with_past(allowed, past_len)


def causal_allowed(ids: torch.Tensor, layout: TokenLayout, past_len: int = 0) -> torch.Tensor:
    ids = torch.as_tensor(ids)
    ids = ids[None] if ids.dim() == 1 else ids
    L = ids.shape[1]
    idx = torch.arange(L, device=ids.device)
    allowed = (idx[None, None, :] <= idx[None, :, None]) & (ids != layout.PAD)[:, None, :]
    return _with_past(allowed, past_len)


def build_allowed(rule: str, ids: torch.Tensor, layout: TokenLayout, past_len: int = 0,
                  levels: torch.Tensor | None = None) -> torch.Tensor:
    """Dispatch by rule name. ``levels`` (token_level and bidirectional: the ``token_levels`` of the whole
    sequence, sliced) must cover the same L tokens as ``ids``."""
    if rule in ("token_level", "bidirectional"):
        if levels is None:
            levels = token_levels(ids, layout)
        if rule == "bidirectional":
            levels = bidirectional_levels(levels)
        return token_level_allowed(levels, past_len)
    if rule == "released":
        return released_allowed(ids, layout, past_len)
    if rule == "causal":
        return causal_allowed(ids, layout, past_len)
    raise VlaBenchError(f"unknown attention mask rule {rule!r}; choose one of {', '.join(RULES)}")


def additive(allowed: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """bool [B, L, K] -> [B, 1, L, K] bias: 0 where allowed, the dtype's most negative finite value elsewhere."""
    bias = torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)
    bias.masked_fill_(~allowed, torch.finfo(dtype).min)
    return bias[:, None]
