"""UD-VLA token layout and attention masks (spec sections 1.3, 1.4, 2)."""
import pytest
import torch

from vla_bench.adapters.udvla.layout import bridge_layout, calvin_layout, tiny_layout
from vla_bench.adapters.udvla.masks import additive, build_allowed, token_levels

pytestmark = pytest.mark.udvla


def test_calvin_lengths_and_ids():
    lay = calvin_layout()
    assert lay.vocab_size == 184622 and lay.MASK == 151848 and lay.BOA == 151844 and lay.EOA == 151845
    assert (lay.BOS, lay.IMG, lay.BOI, lay.EOI, lay.EOF, lay.code_start) == (151849, 151851, 151852, 151853, 151847, 151854)
    assert lay.view_len(25, 25) == 636 and lay.view_len(10, 10) == 111
    assert lay.image_len == 747 and lay.gen_len == 817 and bridge_layout().gen_len == 708
    frame = lay.frame_image(list(range(625)), 25, 25)
    assert frame[:9] == [151852, 16, 9, 17, 20, 9, 17, 20, 151851] and frame[-2:] == [151847, 151853]
    assert lay.header(10, 10) == [16, 9, 16, 15, 9, 16, 15]
    assert lay.action_id(0) == 151642 and lay.fast_token(150619) == 1023
    assert lay.action_id_range == (150619, 151642)


def test_action_window_round_trip_and_eoa_truncation():
    lay = calvin_layout()
    win = lay.action_window([5, 0, 1023])
    assert len(win) == 70 and win[0] == lay.BOA and win[4] == lay.EOA and set(win[5:]) == {lay.MASK}
    assert lay.fast_from_action_window(win) == [5, 0, 1023]
    # tokens after the first EOA are ignored; no EOA -> everything after BOA
    assert lay.fast_from_action_window([lay.BOA, lay.action_id(7), lay.EOA, lay.action_id(9)]) == [7]
    assert lay.fast_from_action_window([lay.BOA, lay.action_id(7), lay.action_id(9)]) == [7, 9]
    with pytest.raises(Exception):
        lay.action_window(list(range(69)))


def _sequence():
    """[BOS t t][cur 1 view][fut 1 view][BOA a a EOA MASK MASK][PAD PAD] with 1x1 grids."""
    lay = tiny_layout(fast_vocab=64, codebook=16, static=(1, 1), gripper=None, action_len=6)
    text = [lay.BOS, 3, 4]
    cur, fut = lay.frame([[1]]), lay.frame([[2]])
    act = lay.action_window([1, 2])
    ids = text + cur + fut + act + [lay.PAD, lay.PAD]
    n_t, n_c, n_f, n_a = len(text), len(cur), len(fut), len(act)
    spans = {"text": range(0, n_t), "cur": range(n_t, n_t + n_c), "fut": range(n_t + n_c, n_t + n_c + n_f),
             "act": range(n_t + n_c + n_f, n_t + n_c + n_f + n_a), "pad": range(len(ids) - 2, len(ids))}
    return lay, torch.tensor(ids), spans


def _sees(allowed, spans, a, b):
    return allowed[0][list(spans[a])][:, list(spans[b])]


def test_token_level_mask_per_block_pair():
    lay, ids, sp = _sequence()
    lv = token_levels(ids, lay)
    assert set(lv[list(sp["text"])].tolist()) == {0} and set(lv[list(sp["cur"])].tolist()) == {1}
    assert set(lv[list(sp["fut"])].tolist()) == {2} and set(lv[list(sp["act"])].tolist()) == {3}
    assert set(lv[list(sp["pad"])].tolist()) == {-1}
    al = build_allowed("token_level", ids[None], lay)
    t = _sees(al, sp, "text", "text")
    assert torch.equal(t, torch.tril(torch.ones_like(t)))                    # text causal
    for blk in ("cur", "fut", "act"):
        assert _sees(al, sp, blk, blk).all()                                   # bidirectional inside
    assert _sees(al, sp, "cur", "text").all() and _sees(al, sp, "fut", "cur").all()
    assert _sees(al, sp, "act", "fut").all() and _sees(al, sp, "act", "text").all()
    for q, k in (("text", "cur"), ("cur", "fut"), ("fut", "act"), ("cur", "act"), ("text", "act")):
        assert not _sees(al, sp, q, k).any(), (q, k)                          # nothing flows backward
    for q in ("text", "cur", "fut", "act", "pad"):
        assert not _sees(al, sp, q, "pad").any()                               # PAD keys blocked


def test_released_mask_one_span_and_post_eoa_block():
    lay, ids, sp = _sequence()
    al = build_allowed("released", ids[None], lay)
    t = _sees(al, sp, "text", "text")
    assert torch.equal(t, torch.tril(torch.ones_like(t)))
    assert not _sees(al, sp, "text", "cur").any()
    a = list(sp["act"])
    eoa = a[3]
    span = list(sp["cur"]) + list(sp["fut"]) + a[:4]                           # first BOI .. EOA
    assert al[0][span][:, span].all()                                          # current <-> action both ways
    post = a[4:]                                                                # MASK padding after EOA
    assert al[0][post][:, : eoa + 1].all() and not al[0][span][:, post].any()
    assert not al[0][post[0], post[1]] and al[0][post[1], post[0]]            # causal among themselves
    assert not _sees(al, sp, "act", "pad").any()


def test_causal_mask_past_offset_and_additive():
    lay, ids, sp = _sequence()
    seg = ids[None, 5:12]
    for rule in ("causal", "released", "token_level"):
        levels = token_levels(ids, lay)[None, 5:12] if rule == "token_level" else None
        al = build_allowed(rule, seg, lay, past_len=5, levels=levels)
        assert al.shape == (1, 7, 12) and al[0, :, :5].all()                  # past columns all visible
    al = build_allowed("causal", ids[None], lay)
    assert not al[0, 0, 1] and al[0, 1, 0]
    bias = additive(al)
    assert bias.shape == (1, 1, len(ids), len(ids)) and bias[0, 0, 1, 0] == 0
    assert bias[0, 0, 0, 1] == torch.finfo(torch.float32).min
    with pytest.raises(Exception, match="unknown attention mask rule"):
        build_allowed("nope", ids[None], lay)
