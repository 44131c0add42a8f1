"""The decoder-only backbone: transformers' ``Emu3ForCausalLM`` fed a custom 4-D mask.

``Backbone`` hides the transformers cache/kwarg details behind two calls: ``hidden`` (ids, bool mask,
positions, optional prefix cache) and ``project`` (LM head, optionally on an id subset: the
decoding-space restriction makes every other logit -inf anyway, so skipping them is exact and fast).
Logits are float32.
"""
from __future__ import annotations

import inspect

import torch

from vla_bench.adapters.udvla.layout import TokenLayout
from vla_bench.adapters.udvla.masks import additive


def text_config(layout: TokenLayout, hidden_size: int = 4096, intermediate_size: int = 14336,
                num_hidden_layers: int = 32, num_attention_heads: int = 32, num_key_value_heads: int = 8,
                max_position_embeddings: int = 1650, rope_theta: float = 1e6, rms_norm_eps: float = 1e-5,
                attention_dropout: float = 0.0):
    """An ``Emu3TextConfig`` for a layout (defaults: the released 8B shape)."""
    from transformers import Emu3TextConfig

    return Emu3TextConfig(
        vocab_size=layout.vocab_size, hidden_size=hidden_size, intermediate_size=intermediate_size,
        num_hidden_layers=num_hidden_layers, num_attention_heads=num_attention_heads,
        num_key_value_heads=num_key_value_heads, hidden_act="silu",
        max_position_embeddings=max_position_embeddings, rms_norm_eps=rms_norm_eps,
        pad_token_id=layout.PAD, bos_token_id=layout.BOS, eos_token_id=layout.EOS,
        rope_parameters={"rope_type": "default", "rope_theta": rope_theta},
        attention_dropout=attention_dropout, tie_word_embeddings=False,
    )


def tiny_config(layout: TokenLayout, hidden_size: int = 32, layers: int = 2, heads: int = 4, kv_heads: int = 2,
                intermediate_size: int = 64, max_position_embeddings: int = 2048):
    return text_config(layout, hidden_size=hidden_size, intermediate_size=intermediate_size,
                       num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=kv_heads,
                       max_position_embeddings=max_position_embeddings)


def build_lm(config, attn_implementation: str = "sdpa", seed: int | None = 0, device: str = "cpu",
             dtype: torch.dtype = torch.float32, empty: bool = False):
    """A randomly initialised ``Emu3ForCausalLM`` (seeded), or with ``empty`` uninitialised on 'meta'
    so a checkpoint can be assigned into it without holding two copies."""
    from transformers import Emu3ForCausalLM

    config._attn_implementation = attn_implementation
    if empty:
        with torch.device("meta"):
            return Emu3ForCausalLM(config)
    gen_state = torch.random.get_rng_state()
    if seed is not None:
        torch.manual_seed(seed)
    try:
        model = Emu3ForCausalLM(config)
    finally:
        torch.random.set_rng_state(gen_state)
    return model.to(device=device, dtype=dtype).eval()


def random_lm(config, device: str = "cpu", dtype: torch.dtype = torch.bfloat16, seed: int = 0, std: float = 0.02):
    """A randomly initialised ``Emu3ForCausalLM`` built straight on ``device`` in ``dtype`` (no float32 copy
    on the host): for speed and memory measurements of the released 8B shape. Linear/embedding weights
    ~ N(0, std), norms 1; RoPE buffers rebuilt (they are non-persistent)."""
    lm = build_lm(config, empty=True)
    lm = lm.to(dtype=dtype).to_empty(device=device)
    gen = torch.Generator(device=device).manual_seed(seed)
    with torch.no_grad():
        for name, p in lm.named_parameters():
            if p.dim() >= 2:
                p.normal_(0.0, std, generator=gen)
            else:
                p.fill_(1.0)
    lm.model.rotary_emb = type(lm.model.rotary_emb)(config=config).to(device)
    return lm.eval()


def _cache_kwarg(model) -> str:
    params = inspect.signature(model.model.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


def new_cache(model):
    from transformers import DynamicCache

    return DynamicCache(config=model.config)


def crop_cache(cache, length: int) -> None:
    """Cut every layer of a DynamicCache back to its first ``length`` positions."""
    layers = getattr(cache, "layers", None)
    if layers is None:  # older transformers
        cache.crop(length)
        return
    for layer in layers:
        if getattr(layer, "keys", None) is not None and layer.keys.numel():
            layer.keys = layer.keys[..., :length, :]
            layer.values = layer.values[..., :length, :]


def cache_length(cache) -> int:
    return 0 if cache is None else int(cache.get_seq_length())


class Backbone:
    """Wraps an ``Emu3ForCausalLM`` with UD-VLA's calling convention."""

    def __init__(self, lm, layout: TokenLayout) -> None:
        self.lm = lm
        self.layout = layout
        self._kw = _cache_kwarg(lm)

    @property
    def device(self) -> torch.device:
        return next(self.lm.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.lm.parameters()).dtype

    def hidden(self, ids: torch.Tensor, allowed: torch.Tensor | None = None, cache=None, start: int | None = None,
               bias: torch.Tensor | None = None, positions: torch.Tensor | None = None) -> torch.Tensor:
        """Final hidden states [B, L, H] for ``ids`` [B, L] placed after the cache (positions continue
        from the cache length unless ``start`` says otherwise, or are given per sample as ``positions`` [B, L]).
        The cache, if given, grows by L. The mask is ``allowed`` (bool [B, L, K]) or an already built ``bias``
        (``additive`` of it)."""
        if positions is not None:
            pos = positions.to(ids.device)
        else:
            past = cache_length(cache)
            start = past if start is None else start
            pos = torch.arange(start, start + ids.shape[1], device=ids.device)[None].expand(ids.shape[0], -1)
        if bias is None:
            if allowed is None:
                raise ValueError("Backbone.hidden needs an attention mask: allowed or bias")
            bias = additive(allowed.to(ids.device), self.dtype)
        mask = bias.to(ids.device)
        out = self.lm.model(input_ids=ids, attention_mask=mask, position_ids=pos,
                            use_cache=cache is not None, **{self._kw: cache})
        return out.last_hidden_state

    def project(self, hidden: torch.Tensor, subset: torch.Tensor | None = None) -> torch.Tensor:
        """LM-head logits in float32, over all ids or only over ``subset`` (1-D id tensor)."""
        w = self.lm.lm_head.weight
        if subset is not None:
            w = self._rows(w, subset)
        return torch.nn.functional.linear(hidden, w).float()

    def logits(self, ids, allowed, cache=None, start=None):
        return self.project(self.hidden(ids, allowed, cache, start))

    def _rows(self, w: torch.Tensor, subset: torch.Tensor) -> torch.Tensor:
        """LM-head rows of ``subset``; under no_grad kept per subset tensor while the weights are unchanged
        (AR projects one position per call, so re-gathering the rows each time is a large share of its step)."""
        if torch.is_grad_enabled():
            return w.index_select(0, subset.to(w.device))
        store = self.__dict__.setdefault("_row_cache", {})
        hit = store.get(id(subset))
        wkey = (w.data_ptr(), w._version, w.dtype, w.device)
        if hit is None or hit[0] is not subset or hit[1] != wkey:
            if len(store) >= 4:
                store.clear()
            hit = store[id(subset)] = (subset, wkey, w.index_select(0, subset.to(w.device)))
        return hit[2]
