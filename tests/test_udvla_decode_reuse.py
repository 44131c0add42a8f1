"""The decoding hot loop reuses its attention mask and LM-head rows; the reuse must stay exact."""
import pytest
import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.context import PrefixContext
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout
from vla_bench.adapters.udvla.masks import RULES, additive

pytestmark = pytest.mark.udvla


@pytest.fixture(scope="module")
def setup():
    lay = tiny_layout(fast_vocab=64, codebook=32, static=(3, 3), gripper=(2, 2), action_len=16)
    bb = Backbone(build_lm(tiny_config(lay), seed=1), lay)
    prefix = torch.tensor(lay.prefix(ByteTextTokenizer().encode("push the red block"), [[1] * 9, [2] * 4]))
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    return lay, bb, prefix, window


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("cache", [True, False])
def test_reused_mask_equals_fresh_mask(setup, rule, cache):
    lay, bb, prefix, window = setup
    ctx = PrefixContext(bb, prefix, rule, use_cache=cache)
    past = ctx.P if cache else 0
    boa = int((window == lay.BOA).nonzero()[0])
    codes = window.clone()
    codes[window == lay.MASK] = lay.code_id(3)          # denoised image/action content, same structure
    with_eoa = window.clone()
    with_eoa[boa + 2] = lay.EOA                         # a committed EOA changes the released mask
    for w in (window, codes, with_eoa, window):
        full = torch.cat([prefix, w])
        got = ctx._bias(full, past)
        assert torch.equal(got, additive(ctx._allowed(full, past), bb.dtype))
    if rule == "released":
        a = ctx._bias(torch.cat([prefix, window]), past).clone()
        assert not torch.equal(a, ctx._bias(torch.cat([prefix, with_eoa]), past))


def test_head_rows_follow_weight_updates(setup):
    lay, bb, prefix, window = setup
    ctx = PrefixContext(bb, prefix, "causal")
    h = torch.randn(3, bb.lm.config.hidden_size)
    w = bb.lm.lm_head.weight
    with torch.no_grad():
        first = bb.project(h, ctx.image_ids)
        assert torch.equal(first, h @ w[ctx.image_ids].T)
        old = w.detach().clone()
        w.add_(1.0)                                     # an in-place update (optimizer step)
        try:
            assert torch.allclose(bb.project(h, ctx.image_ids), h @ w[ctx.image_ids].T)
            assert not torch.allclose(bb.project(h, ctx.image_ids), first)
        finally:
            w.copy_(old)
