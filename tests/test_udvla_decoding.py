"""JD3P and the baseline decoders on a tiny Emu3 model (spec sections 4, 5)."""
import math

import pytest
import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.context import ACTION, IMAGE, PrefixContext, id_sets, window_kinds
from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
from vla_bench.adapters.udvla.jd3p import jd3p_decode, paper_reveal_count, released_keep_masked, released_taus
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout

pytestmark = pytest.mark.udvla



@pytest.fixture(scope="module")
def setup():
    lay = tiny_layout(fast_vocab=64, codebook=32, static=(3, 3), gripper=(2, 2), action_len=16)
    bb = Backbone(build_lm(tiny_config(lay), seed=1, dtype=torch.float64), lay)
    prefix = torch.tensor(lay.prefix(ByteTextTokenizer().encode("push the red block"), [[1] * 9, [2] * 4]))
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    return lay, bb, prefix, window


def test_paper_schedule_values():
    T = 10
    assert paper_reveal_count(1, T, 100) == max(1, round((1 - math.cos(math.pi / 2 / 11)) * 100)) == 1
    assert paper_reveal_count(8, T, 50) == round((1 - math.cos(math.pi / 2 * 8 / 11)) * 50)
    assert paper_reveal_count(T, T, 37) == 37 and paper_reveal_count(3, T, 0) == 0


def test_released_schedule_calvin_profile():
    L, T, masked = 817, 72, 812
    commits = []
    for k in range(1, T + 1):
        m = released_keep_masked(k, T, L, masked)
        commits.append(masked - m)
        masked = m
    assert commits[:8] == [1] * 8 and sum(commits) == 811 and 15 <= max(commits) <= 19
    taus = released_taus(T)
    assert abs(taus[0] - (1 - 1 / 72)) < 1e-12 and taus[-1] == 0.0


def _check_restriction(lay, window, result):
    img_ids, act_ids = (set(s.tolist()) for s in id_sets(lay))
    kinds = window_kinds(window, lay)
    out = result.window
    fixed = kinds == -1
    assert torch.equal(out[fixed], window[fixed])                       # BOI/EOI/BOA untouched
    eoa = [i for i in range(len(out)) if kinds[i] == ACTION and out[i] == lay.EOA]
    for i in range(len(out)):
        if kinds[i] == IMAGE:
            assert int(out[i]) in img_ids
        elif kinds[i] == ACTION:
            if eoa and i > eoa[0]:
                assert out[i] == lay.MASK                                # fixed to MASK after the first EOA
            else:
                assert int(out[i]) in act_ids
    assert result.positions == (eoa[0] + 1 if eoa else len(out))


@pytest.mark.parametrize("variant", ["paper", "released"])
def test_jd3p_restriction_and_determinism(setup, variant):
    lay, bb, prefix, window = setup
    runs = [jd3p_decode(PrefixContext(bb, prefix, "token_level"), window, steps=6, seed=s, variant=variant)
            for s in (0, 0, 1)]
    for r in runs:
        _check_restriction(lay, window, r)
        assert r.forwards <= 6
    assert torch.equal(runs[0].window, runs[1].window)
    assert not torch.equal(runs[0].window, runs[2].window)


@pytest.mark.parametrize("variant", ["paper", "released"])
def test_kv_cache_equals_recompute(setup, variant):
    lay, bb, prefix, window = setup
    a = jd3p_decode(PrefixContext(bb, prefix, "token_level", use_cache=True), window, steps=6, seed=3, variant=variant)
    b = jd3p_decode(PrefixContext(bb, prefix, "token_level", use_cache=False), window, steps=6, seed=3, variant=variant)
    assert torch.equal(a.window, b.window)
    c = id_decode(PrefixContext(bb, prefix, "token_level", use_cache=True), window, 4, 3, seed=3)
    d = id_decode(PrefixContext(bb, prefix, "token_level", use_cache=False), window, 4, 3, seed=3)
    assert torch.equal(c.window, d.window)


class _EoaBiased(Backbone):
    """Adds a large bonus to EOA (and a smaller one to one action id) so that EOA is committed early."""

    def project(self, hidden, subset=None):
        logits = super().project(hidden, subset)
        if subset is not None and self.layout.EOA in subset.tolist():
            col = subset.tolist().index(self.layout.EOA)
            logits[..., col] += 4.0
        return logits


@pytest.mark.parametrize("variant", ["paper", "released"])
def test_eoa_handling(setup, variant):
    lay, bb, prefix, window = setup
    biased = _EoaBiased(bb.lm, lay)
    r = jd3p_decode(PrefixContext(biased, prefix, "token_level"), window, steps=6, seed=0, variant=variant)
    _check_restriction(lay, window, r)
    assert r.positions < len(window)                                     # EOA was produced
    assert (r.window[r.positions:] == lay.MASK).all()


def test_baseline_decoders(setup):
    lay, bb, prefix, window = setup
    ar = ar_decode(PrefixContext(bb, prefix, "causal"), window, stop_at_eoa=False)
    assert ar.forwards == len(window) - 1
    jac = jacobi_decode(PrefixContext(bb, prefix, "causal"), window, block=8, max_iter=20, stop_at_eoa=False)
    # Jacobi converges to the greedy AR fixed point
    assert torch.equal(jac.window, ar.window)
    ar_eoa = ar_decode(PrefixContext(bb, prefix, "causal"), window)
    _check_restriction(lay, window, ar_eoa)
    idr = id_decode(PrefixContext(bb, prefix, "token_level"), window, image_steps=4, action_steps=3, seed=0)
    _check_restriction(lay, window, idr)
    assert idr.forwards <= 4 + 3 + 1


def test_jacobi_fixed_point_and_forced_eoa(setup):
    """Benchmark settings: Jacobi iterated to its fixed point is greedy AR; eoa_at ends both at one slot."""
    lay, bb, prefix, window = setup
    ar = ar_decode(PrefixContext(bb, prefix, "causal"), window, eoa_at=5)
    jac = jacobi_decode(PrefixContext(bb, prefix, "causal"), window, block=8, max_iter=None, eoa_at=5)
    boa = int((window == lay.BOA).nonzero()[0])
    assert ar.positions == jac.positions == boa + 6 and ar.window[boa + 5] == lay.EOA
    assert torch.equal(ar.window, jac.window)
    assert ar.forwards == boa + 5                                        # one forward per token after the prefix
    assert max(jac.info["iterations"]) <= 8
