"""Training objective (spec section 3): stage (i) world-model and stage (ii) joint sequences, the
mask-predict corruption with the cosine ratio, and the omega-weighted, shifted cross-entropy."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from vla_bench.adapters.udvla.layout import TokenLayout
from vla_bench.adapters.udvla.masks import build_allowed, token_levels

IGNORE = -100


@dataclass
class Sample:
    """One sequence: ids plus the [start, end) of its future-image window (None: an actions-only sequence,
    no visual chain of thought) and its action window (BOA..EOA, padding excluded); ``levels`` are the
    hybrid-mask levels of the clean sequence."""

    ids: torch.Tensor
    image_span: tuple[int, int] | None
    action_span: tuple[int, int] | None
    levels: torch.Tensor


def stage2_sample(layout: TokenLayout, text_ids, current_codes, future_codes, fast_tokens) -> Sample:
    """[BOS, text][current views][future views][BOA, actions, EOA, MASK...] (spec 1.4). A layout without
    ``future_image`` (or ``future_codes=None``) gives [BOS, text][current views][BOA, actions, EOA, MASK...]."""
    prefix = layout.prefix(text_ids, current_codes)
    fut = layout.frame(future_codes) if future_codes is not None and layout.future_image else []
    act = layout.action_window(fast_tokens)
    ids = torch.tensor(prefix + fut + act)
    a0 = len(prefix) + len(fut)
    return Sample(ids, (len(prefix), a0) if fut else None, (a0, a0 + len(fast_tokens) + 2),
                  token_levels(ids, layout))


def stage1_sample(layout: TokenLayout, text_ids, frames) -> Sample:
    """[BOS, text][frame_1]...[frame_k]: a world-model sequence; frames 2..k are the targets."""
    ids = [layout.BOS, *text_ids]
    first_end = None
    for f in frames:
        ids += layout.frame(f)
        first_end = first_end or len(ids)
    ids_t = torch.tensor(ids)
    return Sample(ids_t, (first_end, len(ids)), None, token_levels(ids_t, layout))


def mask_ratio(u: float) -> float:
    """p = max(cos(pi/2 u), 0.1) for u ~ U[0, 1)."""
    return max(math.cos(math.pi / 2 * u), 0.1)


def _maskable(ids: torch.Tensor, layout: TokenLayout, span, is_action: bool, fixbe: bool) -> torch.Tensor:
    seg = ids[span[0]:span[1]]
    if not fixbe:
        return torch.ones_like(seg, dtype=torch.bool)
    if is_action:
        ok = torch.ones_like(seg, dtype=torch.bool)
        ok[seg == layout.BOA] = False
        return ok
    depth = torch.cumsum((seg == layout.BOI).long(), 0) - torch.cumsum((seg == layout.EOI).long(), 0)
    return (depth > 0) & (seg != layout.BOI)


def corrupt(sample: Sample, layout: TokenLayout, generator: torch.Generator, fixbe: bool = True):
    """Mask-predict corruption (spec 3.2): per window draw u, mark max(1, round(p*len)) positions of a
    random permutation, keep only maskable ones (fixbe). Returns (inputs, labels)."""
    inputs, labels = sample.ids.clone(), torch.full_like(sample.ids, IGNORE)
    spans = (([(sample.image_span, False)] if sample.image_span else [])
             + ([(sample.action_span, True)] if sample.action_span else []))
    for span, is_action in spans:
        length = span[1] - span[0]
        u = float(torch.rand((), generator=generator))
        n = max(1, round(mask_ratio(u) * length))
        marked = torch.zeros(length, dtype=torch.bool)
        marked[torch.randperm(length, generator=generator)[:n]] = True
        marked &= _maskable(sample.ids, layout, span, is_action, fixbe)
        idx = torch.arange(span[0], span[1])[marked]
        labels[idx] = sample.ids[idx]
        inputs[idx] = layout.MASK
    return inputs, labels


def class_weights(layout: TokenLayout, omega: float, device=None) -> torch.Tensor:
    w = torch.ones(layout.vocab_size, device=device)
    w[layout.code_start:layout.vocab_size] = omega
    return w


def udvla_loss(logits: torch.Tensor, labels: torch.Tensor, layout: TokenLayout, omega: float = 0.5) -> torch.Tensor:
    """Shifted CE (label i from logits i-1), weight omega on visual-code targets, weighted mean."""
    w = class_weights(layout, omega, logits.device)
    return torch.nn.functional.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(),
                                             labels[:, 1:].reshape(-1), weight=w, ignore_index=IGNORE)


def ntp_labels(sample: Sample) -> torch.Tensor:
    """Stage (i) next-token labels: the target frames' tokens, -100 elsewhere (causal training)."""
    labels = torch.full_like(sample.ids, IGNORE)
    s, e = sample.image_span
    labels[s:e] = sample.ids[s:e]
    return labels


def pad_batch(rows: list[torch.Tensor], value: int) -> torch.Tensor:
    n = max(len(r) for r in rows)
    return torch.stack([torch.cat([r, torch.full((n - len(r),), value, dtype=r.dtype)]) for r in rows])


def batch_loss(backbone, samples: list[Sample], generator: torch.Generator, rule: str = "token_level",
               omega: float = 0.5, fixbe: bool = True, stage: int = 2) -> torch.Tensor:
    """Loss of one micro-batch: stage 2 = mask-predict on the joint sequence; stage 1 = causal NTP on frames."""
    lay = backbone.layout
    if stage == 1:
        inputs = [s.ids for s in samples]
        labels = [ntp_labels(s) for s in samples]
        rule, levels = "causal", None
    else:
        pairs = [corrupt(s, lay, generator, fixbe) for s in samples]
        inputs, labels = [p[0] for p in pairs], [p[1] for p in pairs]
        levels = pad_batch([s.levels for s in samples], -1)
    x = pad_batch(inputs, lay.PAD).to(backbone.device)
    y = pad_batch(labels, IGNORE).to(backbone.device)
    allowed = build_allowed(rule, x, lay, levels=None if levels is None else levels.to(x.device))
    logits = backbone.logits(x, allowed)
    return udvla_loss(logits, y, lay, omega)
