"""Training objective, overfitting, checkpoint loaders and image tokenizers (spec sections 3, 7)."""
import numpy as np
import pytest
import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.checkpoint import load_bundle, load_released, save_bundle, write_released
from vla_bench.adapters.udvla.context import PrefixContext
from vla_bench.adapters.udvla.fast import FastTokenizer, smooth_chunks
from vla_bench.adapters.udvla.jd3p import jd3p_decode
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout
from vla_bench.adapters.udvla.masks import build_allowed
from vla_bench.adapters.udvla.training import (IGNORE, batch_loss, corrupt, mask_ratio, stage1_sample,
                                               stage2_sample, udvla_loss)
from vla_bench.adapters.udvla.vq import Emu3ImageTokenizer, TinyVQ, preprocess
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.udvla



def _samples(lay, fast, n=4):
    rng = np.random.default_rng(0)
    out = []
    for i, txt in enumerate(["open", "push", "lift", "turn"][:n]):
        cur, fut = [rng.integers(0, lay.codebook, 9).tolist()], [rng.integers(0, lay.codebook, 9).tolist()]
        out.append(stage2_sample(lay, ByteTextTokenizer().encode(txt), cur, fut,
                                 fast.encode(smooth_chunks(1, 5, 3, seed=100 + i)[0])))
    return out


@pytest.fixture(scope="module")
def small():
    fast = FastTokenizer.fit(smooth_chunks(300, 5, 3, seed=0), scale=10, vocab_size=64)
    lay = tiny_layout(fast_vocab=64, codebook=32, static=(3, 3), gripper=None, action_len=20)
    return lay, fast


def test_corruption_fixbe_and_labels(small):
    lay, fast = small
    s = _samples(lay, fast, 1)[0]
    g = torch.Generator().manual_seed(0)
    assert mask_ratio(0.0) == 1.0 and mask_ratio(0.99) == 0.1
    for _ in range(20):
        x, y = corrupt(s, lay, g, fixbe=True)
        m = x != s.ids
        assert (x[m] == lay.MASK).all() and torch.equal(y[m], s.ids[m]) and (y[~m] == IGNORE).all()
        assert not (m & ((s.ids == lay.BOI) | (s.ids == lay.EOI) | (s.ids == lay.BOA))).any()
        assert not m[: s.image_span[0]].any() and not m[s.action_span[1]:].any()   # never text/current/padding
        assert m[s.image_span[0]:s.image_span[1]].any() or m[s.action_span[0]:s.action_span[1]].any()


def test_loss_shift_and_omega(small):
    lay, _ = small
    torch.manual_seed(0)
    logits = torch.randn(1, 5, lay.vocab_size)
    labels = torch.tensor([[IGNORE, lay.code_start + 3, IGNORE, lay.action_id(2), IGNORE]])
    lp = torch.log_softmax(logits, -1)
    nll_img, nll_act = -lp[0, 0, lay.code_start + 3], -lp[0, 2, lay.action_id(2)]   # predicted from i-1
    for omega in (1.0, 0.5):
        want = (omega * nll_img + nll_act) / (omega + 1)
        assert torch.allclose(udvla_loss(logits, labels, lay, omega), want, atol=1e-5)


def test_stage1_sequence(small):
    lay, _ = small
    s = stage1_sample(lay, [3, 4], [[[1] * 9], [[2] * 9], [[3] * 9]])
    assert len(s.ids) == 3 + 3 * lay.image_len and s.image_span == (3 + lay.image_len, len(s.ids))
    assert set(s.levels[3:].tolist()) == {1, 2, 3}


def test_overfit_then_jd3p_recovers(small):
    lay, fast = small
    samples = _samples(lay, fast)
    bb = Backbone(build_lm(tiny_config(lay, hidden_size=64, intermediate_size=128), seed=0), lay)
    opt = torch.optim.AdamW(bb.lm.parameters(), lr=3e-3, weight_decay=0.0)
    g = torch.Generator().manual_seed(0)
    bb.lm.train()
    losses = []
    for _ in range(110):
        loss = batch_loss(bb, samples * 3, g, omega=0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    bb.lm.eval()
    assert np.mean(losses[-10:]) < 0.1 * np.mean(losses[:5])
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    for s in samples:
        i0, a1 = s.image_span[0], s.action_span[1]
        r = jd3p_decode(PrefixContext(bb, s.ids[:i0], "token_level"), window, steps=8, seed=0, temperature=0)
        assert torch.equal(r.window[: a1 - i0], s.ids[i0:a1])
        assert lay.fast_from_action_window(r.window[lay.image_len:].tolist()) == \
            lay.fast_from_action_window(s.ids[s.action_span[0]:a1].tolist())


def test_released_loader_round_trip(tmp_path):
    lay = tiny_layout(fast_vocab=64, codebook=32)
    bb = Backbone(build_lm(tiny_config(lay), seed=4), lay)
    write_released(tmp_path / "ckpt", bb, shards=2)
    loaded, cfg = load_released(tmp_path / "ckpt", fast_vocab=64, views=lay.views)
    assert cfg["architectures"] == ["Emu3MoE"] and loaded.layout.BOA == lay.BOA
    assert loaded.lm.config.num_hidden_layers == 2 and not loaded.lm.config.tie_word_embeddings
    ids = torch.randint(0, lay.vocab_size, (1, 30))
    al = build_allowed("causal", ids, lay)
    assert torch.equal(bb.logits(ids, al), loaded.logits(ids, al))
    # a wrong special id is refused with a message naming the field
    import json
    cfg["boa_token_id"] += 1
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(VlaBenchError, match="boa_token_id"):
        load_released(tmp_path / "ckpt", fast_vocab=64, views=lay.views)


def test_bundle_round_trip(tmp_path, small):
    lay, fast = small
    bb = Backbone(build_lm(tiny_config(lay), seed=2), lay)
    vq = TinyVQ(codebook_size=lay.codebook)
    save_bundle(tmp_path / "b", bb, {"chunk": 5}, fast=fast, vq=vq)
    bb2, meta, fast2, vq2 = load_bundle(tmp_path / "b")
    ids = torch.randint(0, lay.vocab_size, (1, 20))
    al = build_allowed("causal", ids, lay)
    assert torch.equal(bb.logits(ids, al), bb2.logits(ids, al)) and bb2.layout == lay
    c = smooth_chunks(1, 5, 3, seed=2)[0]
    assert fast2.encode(c) == fast.encode(c) and meta["policy"]["chunk"] == 5
    x = torch.rand(1, 3, 24, 24) * 2 - 1
    assert torch.equal(vq.encode(x), vq2.encode(x))


def test_image_tokenizers():
    rng = np.random.default_rng(0)
    imgs = torch.stack([preprocess(rng.integers(0, 255, (200, 200, 3), dtype=np.uint8), 5, 5) for _ in range(2)])
    assert imgs.shape == (2, 3, 40, 40) and imgs.min() >= -1 and imgs.max() <= 1
    torch.manual_seed(1)
    vq = TinyVQ(codebook_size=16)
    codes = vq.encode(imgs)
    assert codes.shape == (2, 5, 5) and codes.max() < 16 and vq.decode(codes).shape == (2, 3, 40, 40)
    smooth = torch.linspace(-1, 1, 40).view(1, 1, 1, 40).expand(2, 3, 40, 40).clone()
    smooth[1] = smooth[1].flip(-1)
    losses = vq.fit(smooth, steps=60, lr=5e-3)
    assert np.mean(losses[-10:]) < 0.5 * losses[0]
    emu = Emu3ImageTokenizer.tiny(codebook_size=32)
    c = emu.encode(imgs)
    assert c.shape == (2, 5, 5) and c.max() < 32 and emu.decode(c).shape == (2, 3, 40, 40)
