"""FAST action tokenizer and action normalisation (spec section 6)."""
import numpy as np
import pytest
from scipy.fft import dct

from vla_bench.adapters.udvla.fast import FastTokenizer, load_fast_plus, smooth_chunks
from vla_bench.adapters.udvla.normalize import ActionNormalizer
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.udvla


@pytest.fixture(scope="module")
def fast_plus():
    try:
        return load_fast_plus(time_horizon=10, action_dim=7)
    except VlaBenchError as exc:
        pytest.skip(f"fast-plus asset pack not available: {exc}")


def calvin_style_chunks(n, seed=0):
    """Recorded-style CALVIN rel_actions chunks (the CALVIN suite is not importable here): smooth
    end-effector deltas as a scripted reach produces them, a +-1 gripper with at most one switch,
    normalised with the released CALVIN q01/q99."""
    rng = np.random.default_rng(seed)
    norm = ActionNormalizer.preset("calvin")
    out = []
    for _ in range(n):
        goal = rng.uniform(-0.5, 0.5, 6)
        t = np.arange(10)[:, None]
        ramp = np.minimum(1.0, (t + rng.uniform(0, 5)) / 6.0)
        rel = goal * np.sin(np.pi * ramp) * 0.8 + rng.normal(0, 0.01, (10, 6))
        g = np.full((10, 1), rng.choice([-1.0, 1.0]))
        if rng.random() < 0.3:
            g[rng.integers(1, 10):] *= -1
        out.append(norm.normalize(np.concatenate([rel, g], axis=1)))
    return out


def _check_round_trip(tok, chunks):
    lens = []
    for c in chunks:
        ids = tok.encode(c)
        lens.append(len(ids))
        dec = tok.decode(ids)
        assert tok.last_decode_ok and dec.shape == c.shape
        q = np.around(dct(c, axis=0, norm="ortho") * tok.params.scale)
        # coefficients come back exactly (above the min_token clamp), so the error is rounding only
        assert np.allclose(dct(dec, axis=0, norm="ortho") * tok.params.scale, q, atol=1e-6)
        err = np.abs(dct(dec, axis=0, norm="ortho") - dct(c, axis=0, norm="ortho")).max()
        assert err <= 0.5 / tok.params.scale + 1e-9
    return lens


def test_fast_plus_round_trip(fast_plus):
    assert (fast_plus.params.scale, fast_plus.vocab_size, fast_plus.params.min_token) == (10, 2048, -354)
    lens = _check_round_trip(fast_plus, smooth_chunks(100, 10, 7, seed=3, gripper_index=6))
    lens += _check_round_trip(fast_plus, calvin_style_chunks(100))
    assert max(lens) <= 68                                             # fits the CALVIN action window


def test_fit_calvin_preset_round_trip_and_save_load(tmp_path):
    train = smooth_chunks(1500, 10, 7, seed=1, gripper_index=6) + calvin_style_chunks(500, seed=1)
    tok = FastTokenizer.fit(train, scale=50, vocab_size=1024)
    # an all -1 chunk dimension sets the DC minimum: min_token = -round(50 sqrt(10)) = -158 (spec 6.4)
    assert tok.params.min_token == -158 and len(tok.bpe.get_vocab()) == 1024
    lens = _check_round_trip(tok, calvin_style_chunks(100, seed=7))
    assert max(lens) <= 68
    tok.save(tmp_path / "fast")
    again = FastTokenizer.load(tmp_path / "fast")
    c = calvin_style_chunks(1, seed=9)[0]
    assert again.encode(c) == tok.encode(c) and again.params == tok.params


def test_decode_padding_truncation_and_guards(fast_plus):
    c = smooth_chunks(1, 10, 7, seed=5)[0]
    ids = fast_plus.encode(c)
    short = fast_plus.decode(ids[: len(ids) // 2])                    # right-padded with zero coefficients
    assert short.shape == (10, 7) and not fast_plus.last_decode_ok
    long = fast_plus.decode(ids + ids)                                 # truncated to T*D
    assert long.shape == (10, 7)
    assert np.allclose(fast_plus.decode(ids + [5000]), fast_plus.decode(ids))   # out-of-range id dropped
    with pytest.raises(VlaBenchError, match="time_horizon"):
        load_fast_plus().decode(ids)
    with pytest.raises(VlaBenchError):
        fast_plus.encode(np.zeros(7))


def test_normalizer_presets_round_trip(tmp_path):
    n = ActionNormalizer.preset("calvin")
    a = np.array([[0.1, -0.2, 0.3, 0.0, 0.1, -0.5, 0.9]])
    assert np.allclose(n.unnormalize(n.normalize(a)), a, atol=1e-6)
    assert np.allclose(n.normalize(np.array([[5.0] * 7])), 1.0)        # clipped to [-1, 1]
    assert np.allclose(n.unnormalize(np.full((1, 7), -1.0)), n.q01)
    n.save(tmp_path / "n.json")
    assert np.allclose(ActionNormalizer.load(tmp_path / "n.json").q99, n.q99)
    data = np.random.default_rng(0).uniform(-2, 2, (20000, 3))
    fit = ActionNormalizer.fit(data)
    assert np.allclose(fit.q01, -1.96, atol=0.02) and np.allclose(fit.q99, 1.96, atol=0.02)
    with pytest.raises(VlaBenchError):
        n.normalize(np.zeros((1, 6)))


def _chunk_from_coefficients(q, scale):
    from scipy.fft import idct

    return idct(np.asarray(q, dtype=np.float64) / scale, axis=0, norm="ortho")


def test_fit_keeps_spaces_so_space_dot_chunks_survive_save(tmp_path):
    """Coefficients min_token+32, min_token+46 make the characters ' .' in the chunk string; the official fit
    turns clean-up off, so decode (before and after save/load) must give them back."""
    scale, lo, rng = 10, -60, np.random.default_rng(0)
    train = []
    for _ in range(300):
        q = rng.integers(lo + 1, lo + 120, (4, 3))
        q[0, 0] = lo                                                     # every chunk fixes min_token = lo
        train.append(_chunk_from_coefficients(q, scale))
    q = rng.integers(lo + 60, lo + 120, (4, 3))
    q[0, 0], q[1, 0], q[1, 1] = lo, lo + 32, lo + 46                     # flat order: index 3, 4 -> " ."
    chunk = _chunk_from_coefficients(q, scale)
    train += [chunk] * 3
    tok = FastTokenizer.fit(train, scale=scale, vocab_size=256)
    assert tok.params.min_token == lo and " ." in tok.chunk_string(chunk)
    assert not tok.clean_up_spaces
    assert np.allclose(tok.decode(tok.encode(chunk)), chunk) and tok.last_decode_ok
    tok.save(tmp_path / "fast")
    again = FastTokenizer.load(tmp_path / "fast")
    assert not again.clean_up_spaces
    ids = again.encode(chunk)
    assert ids == tok.encode(chunk)
    assert np.allclose(again.decode(ids), chunk) and again.last_decode_ok
    again.clean_up_spaces = True                                         # what the old fit did: " ." -> "."
    assert not np.allclose(again.decode(ids), chunk)
