"""What every decoder shares: the prefix (optionally KV-cached once), shifted predictions for a window,
and the decoding-space restriction (image positions -> image ids, action positions -> action ids + EOA)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from vla_bench.adapters.udvla.backbone import Backbone, cache_length, crop_cache, new_cache
from vla_bench.adapters.udvla.layout import TokenLayout
from vla_bench.adapters.udvla.masks import additive, build_allowed, token_levels

IMAGE, ACTION, FIXED = 0, 1, -1


@dataclass
class DecodeResult:
    """``window``: the final gen window (MASK after the first EOA). ``positions``: gen positions decided,
    up to and including the first EOA (L when there is none). ``forwards``: model calls after the prefill."""

    window: torch.Tensor
    positions: int
    forwards: int
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


def id_sets(layout: TokenLayout, extra_action_id: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Allowed ids: image = codes + IMG + EOF + header characters; action = V_a action ids + EOA
    (``extra_action_id``: the released code's V_a+1 ids, one below the range)."""
    image = torch.cat([torch.arange(layout.code_start, layout.vocab_size),
                       torch.tensor([layout.IMG, layout.EOF, *layout.header_ids()])])
    lo, hi = layout.action_id_range
    action = torch.cat([torch.arange(lo - (1 if extra_action_id else 0), hi + 1), torch.tensor([layout.EOA])])
    return torch.unique(image), torch.unique(action)


def window_kinds(window: torch.Tensor, layout: TokenLayout) -> torch.Tensor:
    """Per position of an init window: IMAGE / ACTION for positions to generate, FIXED for pre-filled ones."""
    kinds = torch.full_like(window, FIXED)
    boa = (window == layout.BOA).nonzero()
    start_a = int(boa[0]) if len(boa) else len(window)
    masked = window == layout.MASK
    kinds[:start_a][masked[:start_a]] = IMAGE
    kinds[start_a:][masked[start_a:]] = ACTION
    return kinds


def first_eoa(window: torch.Tensor, layout: TokenLayout) -> int | None:
    hit = (window == layout.EOA).nonzero()
    return int(hit[0]) if len(hit) else None


class PrefixContext:
    """Runs windows after a fixed prefix. With ``use_cache`` the prefix is computed once and its KV cache
    is reused (cropped back after every window); without it the whole sequence is recomputed."""

    def __init__(self, backbone: Backbone, prefix: torch.Tensor, rule: str, use_cache: bool = True,
                 extra_action_id: bool = False) -> None:
        self.bb, self.layout, self.rule, self.use_cache = backbone, backbone.layout, rule, use_cache
        self.prefix = prefix.to(backbone.device).long()
        self.image_ids, self.action_ids = (s.to(backbone.device) for s in id_sets(self.layout, extra_action_id))
        self.cache = None
        self.forwards = 0
        lay = self.layout
        self._structural = torch.tensor([lay.BOI, lay.EOI, lay.BOA, lay.EOA, lay.PAD], device=self.prefix.device)
        self._bias_key, self._bias_val = None, None
        if use_cache:
            self.cache = new_cache(backbone.lm)
            self.last_hidden = self._run(self.prefix, 0)[:, -1:]

    @property
    def P(self) -> int:
        return len(self.prefix)

    def _allowed(self, full: torch.Tensor, start: int) -> torch.Tensor:
        seg = full[start:][None]
        levels = (token_levels(full, self.layout)[start:][None] if self.rule in ("token_level", "bidirectional")
                  else None)
        return build_allowed(self.rule, seg, self.layout, past_len=start, levels=levels)

    def _bias(self, full: torch.Tensor, start: int) -> torch.Tensor:
        """Additive mask for ``full[start:]`` after ``start`` visible positions. Every rule depends on the
        ids only through where the structural ids (BOI/EOI/BOA/EOA/PAD) sit, so a denoising loop, whose
        window changes only in code/action ids, reuses one mask instead of rebuilding [L, P+L] each step."""
        seg = full[start:]
        hit = torch.isin(seg, self._structural).nonzero()[:, 0]
        key = (start, len(seg), hit.tolist(), seg[hit].tolist())
        if self._bias_key != key:  # one entry: AR/Jacobi/extend change the length every call anyway
            self._bias_key, self._bias_val = key, additive(self._allowed(full, start), self.bb.dtype)
        return self._bias_val

    def _run(self, ids: torch.Tensor, past: int) -> torch.Tensor:
        full = torch.cat([self.prefix[:past], ids]) if past else ids
        return self.bb.hidden(ids[None], bias=self._bias(full, past), cache=self.cache, start=past)

    def predict(self, window: torch.Tensor, keep: bool = False) -> torch.Tensor:
        """Hidden states [L, H] that predict each window position (shift: position j from j-1).
        ``keep`` leaves the window in the cache (it becomes part of the prefix, see ``extend``)."""
        window = window.to(self.prefix.device)
        self.forwards += 1
        if self.use_cache:
            h = self._run(window, self.P)
            if not keep:
                crop_cache(self.cache, self.P)
            out = torch.cat([self.last_hidden, h[:, :-1]], dim=1)[0]
            self._last_window_hidden = h[:, -1:]
            return out
        full = torch.cat([self.prefix, window])
        h = self.bb.hidden(full[None], bias=self._bias(full, 0), cache=None, start=0)
        self._last_window_hidden = h[:, -1:]
        return h[0, self.P - 1:self.P + len(window) - 1]

    def extend(self, ids: torch.Tensor, already_cached: bool = False) -> None:
        """Append ids to the prefix (ID's action phase, Jacobi/AR acceptance)."""
        ids = ids.to(self.prefix.device).long()
        if self.use_cache and not already_cached:
            self.forwards += 1
            h = self._run(ids, self.P)
            self._last_window_hidden = h[:, -1:]
        if self.use_cache:
            self.last_hidden = self._last_window_hidden
        self.prefix = torch.cat([self.prefix, ids])
        if self.use_cache:
            assert cache_length(self.cache) == self.P

    def next_hidden(self) -> torch.Tensor:
        """Hidden state [H] after the last window run (predicts the token after it)."""
        return self._last_window_hidden[0, 0]

    def restricted_logits(self, hidden: torch.Tensor, kind: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits over the allowed ids of ``kind``, the ids) for hidden rows [n, H]."""
        ids = self.image_ids if kind == IMAGE else self.action_ids
        return self.bb.project(hidden, ids), ids


class BatchContext:
    """B prefixes (any lengths, one layout) decoded together: what ``PrefixContext`` does for one sample, with
    one batched forward per step. Prefixes are left-padded to the longest one; padded key columns are blocked,
    every sample's positions start at 0 and its mask is built from its own ids (rule, EOA block, levels), so
    each row computes what a batch-of-one call computes. ``use_cache`` prefills the padded prefixes once."""

    def __init__(self, backbone: Backbone, prefixes, rule: str, use_cache: bool = True,
                 extra_action_id: bool = False) -> None:
        self.bb, self.layout, self.rule, self.use_cache = backbone, backbone.layout, rule, use_cache
        self.device = backbone.device
        self.prefixes = [torch.as_tensor(p).to(self.device).long() for p in prefixes]
        if not self.prefixes:
            raise ValueError("BatchContext needs at least one prefix")
        self.B = len(self.prefixes)
        self.lens = [len(p) for p in self.prefixes]
        self.Pmax = max(self.lens)
        self.pad = [self.Pmax - n for n in self.lens]
        self.image_ids, self.action_ids = (s.to(self.device) for s in id_sets(self.layout, extra_action_id))
        lay = self.layout
        self._structural = torch.tensor([lay.BOI, lay.EOI, lay.BOA, lay.EOA, lay.PAD], device=self.device)
        self._mask_memo: dict[int, tuple] = {}
        self._bias_memo = None
        self.forwards = 0
        self.cache, self.last_hidden = None, None
        if use_cache:
            self.cache = new_cache(backbone.lm)
            ids = torch.stack([self._left_pad(p, self.Pmax) for p in self.prefixes])
            pos = self._positions(self.Pmax, 0)
            bias = self._stack_bias([self._sample_allowed(b, self.prefixes[b], 0)[1] for b in range(self.B)],
                                    q_len=self.Pmax, past=0)
            h = self.bb.hidden(ids, bias=bias, cache=self.cache, positions=pos)
            self.last_hidden = h[:, -1:]

    # ---- helpers
    def _left_pad(self, ids: torch.Tensor, n: int) -> torch.Tensor:
        return torch.cat([torch.full((n - len(ids),), self.layout.PAD, device=self.device, dtype=torch.long), ids])

    def _positions(self, length: int, offset: int) -> torch.Tensor:
        """[B, length] position ids: sample b's real tokens from 0 (padding clamped to 0)."""
        idx = torch.arange(length, device=self.device)[None] + offset
        return (idx - torch.tensor(self.pad, device=self.device)[:, None]).clamp(min=0)

    def _sample_allowed(self, b: int, full: torch.Tensor, start: int) -> tuple:
        """(key, bool [L, start+L]) for ``full[start:]`` of sample b (unpadded), memoised per sample on the
        positions of the structural ids, which are all a rule looks at."""
        seg = full[start:]
        hit = torch.isin(seg, self._structural).nonzero()[:, 0]
        key = (start, len(seg), hit.tolist(), seg[hit].tolist())
        memo = self._mask_memo.get(b)
        if memo is None or memo[0] != key:
            levels = (token_levels(full, self.layout)[start:][None]
                      if self.rule in ("token_level", "bidirectional") else None)
            allowed = build_allowed(self.rule, seg[None], self.layout, past_len=start, levels=levels)[0]
            self._mask_memo[b] = memo = (key, allowed)
        return memo

    def _stack_bias(self, allowed: list[torch.Tensor], q_len: int, past: int) -> torch.Tensor:
        """Per-sample allowed -> additive bias in the left-padded frame. ``past`` (= Pmax): window rows [L, P_b+L]
        after the cached prefix -> [B, 1, L, Pmax+L]; ``past=0``: a whole padded sequence of ``q_len`` (prefix,
        or prefix + window), sample rows [n_b, n_b] -> [B, 1, q_len, q_len]. Padded query rows see only
        themselves (their outputs are never used)."""
        K = self.Pmax + q_len if past else q_len
        full = torch.zeros(self.B, q_len, K, dtype=torch.bool, device=self.device)
        for b, a in enumerate(allowed):
            p = self.pad[b]
            if past:  # q_len window rows after the padded prefix: key columns [p:] are the sample's
                full[b, :, p:] = a
            else:     # the padded prefix itself: rows and columns [p:]
                full[b, p:, p:] = a
                idx = torch.arange(p, device=self.device)
                full[b, idx, idx] = True
        return additive(full, self.bb.dtype)

    # ---- the PrefixContext calls decoders use
    def predict(self, windows: torch.Tensor) -> torch.Tensor:
        """Hidden states [B, L, H] that predict each window position (shift: position j from j-1)."""
        windows = windows.to(self.device).long()
        L = windows.shape[1]
        self.forwards += 1
        fulls = [torch.cat([p, w]) for p, w in zip(self.prefixes, windows)]
        start = self.lens if self.use_cache else [0] * self.B
        memos = [self._sample_allowed(b, fulls[b], start[b]) for b in range(self.B)]
        key = tuple(m[0] for m in memos)
        if self._bias_memo is None or self._bias_memo[0] != key:  # every rule: same structure -> same mask
            allowed = [m[1] for m in memos]
            bias = (self._stack_bias(allowed, q_len=L, past=self.Pmax) if self.use_cache
                    else self._stack_bias(allowed, q_len=self.Pmax + L, past=0))
            self._bias_memo = (key, bias)
        bias = self._bias_memo[1]
        if self.use_cache:
            h = self.bb.hidden(windows, bias=bias, cache=self.cache, positions=self._positions(L, self.Pmax))
            crop_cache(self.cache, self.Pmax)
            return torch.cat([self.last_hidden, h[:, :-1]], dim=1)
        n = self.Pmax + L
        ids = torch.stack([self._left_pad(f, n) for f in fulls])
        h = self.bb.hidden(ids, bias=bias, cache=None, positions=self._positions(n, 0))
        return h[:, self.Pmax - 1:self.Pmax + L - 1]

    def restricted_logits(self, hidden: torch.Tensor, kind: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = self.image_ids if kind == IMAGE else self.action_ids
        return self.bb.project(hidden, ids), ids
