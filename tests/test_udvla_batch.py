"""Batched JD3P (one forward per step over B observations) equals B separate calls; GPU-path options."""
import numpy as np
import pytest
import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.context import BatchContext, PrefixContext
from vla_bench.adapters.udvla.decoders import id_decode
from vla_bench.adapters.udvla.jd3p import jd3p_decode, jd3p_decode_batch
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout
from vla_bench.registry import make_policy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation

pytestmark = pytest.mark.udvla

TEXTS = ["push the red block", "open", "lift the blue block from the sliding cabinet", "turn on the lightbulb"]


class _EoaBiased(Backbone):
    """Pushes EOA up by a per-call amount so that samples commit EOA at different steps."""

    bonus = 3.0

    def project(self, hidden, subset=None):
        logits = super().project(hidden, subset)
        if subset is not None and self.layout.EOA in subset.tolist():
            logits[..., subset.tolist().index(self.layout.EOA)] += self.bonus
        return logits


@pytest.fixture(scope="module")
def setup():
    lay = tiny_layout(fast_vocab=64, codebook=32, static=(3, 3), gripper=(2, 2), action_len=16)
    bb = Backbone(build_lm(tiny_config(lay), seed=1, dtype=torch.float64), lay)
    rng = np.random.default_rng(0)
    prefixes = [torch.tensor(lay.prefix(ByteTextTokenizer().encode(t), [rng.integers(0, 32, 9).tolist(),
                                                                         rng.integers(0, 32, 4).tolist()]))
                for t in TEXTS]
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    return lay, bb, prefixes, window


@pytest.mark.parametrize("rule,cache,variant,temperature", [
    ("token_level", True, "paper", 0.0), ("token_level", False, "paper", 0.0), ("released", False, "paper", 0.0),
    ("released", False, "released", 1.0), ("causal", True, "released", 1.0)])
def test_batch_equals_separate_calls(setup, rule, cache, variant, temperature):
    lay, bb, prefixes, window = setup
    assert len({len(p) for p in prefixes}) == len(prefixes)            # different prefix lengths -> padding
    seeds = [3, 4, 5, 6]
    single = [jd3p_decode(PrefixContext(bb, p, rule, use_cache=cache), window, steps=6, seed=s,
                          temperature=temperature, variant=variant) for p, s in zip(prefixes, seeds)]
    bctx = BatchContext(bb, prefixes, rule, use_cache=cache)
    batch = jd3p_decode_batch(bctx, [window] * 4, steps=6, seeds=seeds, temperature=temperature, variant=variant)
    for a, b in zip(single, batch):
        assert torch.equal(a.window, b.window) and a.positions == b.positions and a.forwards == b.forwards
    assert bctx.forwards == max(r.forwards for r in single)


@pytest.mark.parametrize("variant", ["paper", "released"])
def test_batch_per_sample_eoa(setup, variant):
    lay, bb, prefixes, window = setup
    biased = _EoaBiased(bb.lm, lay)
    single = [jd3p_decode(PrefixContext(biased, p, "released", use_cache=False), window, steps=6, seed=i,
                          temperature=0.0 if variant == "paper" else 1.0, variant=variant)
              for i, p in enumerate(prefixes)]
    batch = jd3p_decode_batch(BatchContext(biased, prefixes, "released", use_cache=False), [window] * 4, steps=6,
                              seeds=[0, 1, 2, 3], temperature=0.0 if variant == "paper" else 1.0, variant=variant)
    assert any(r.positions < len(window) for r in single)              # EOA committed
    for a, b in zip(single, batch):
        assert torch.equal(a.window, b.window) and a.positions == b.positions


def test_id_carries_the_temperature(setup):
    lay, bb, prefixes, window = setup
    r = id_decode(PrefixContext(bb, prefixes[0], "released", use_cache=False), window, 4, 3, seed=0,
                  variant="released")
    assert r.info["carry_temperature"] and r.forwards == 4 + 3
    # by hand: one generator, the action phase from the image phase's final tau (0 after the anneal)
    ctx = PrefixContext(bb, prefixes[0], "released", use_cache=False)
    g = torch.Generator().manual_seed(0)
    boa = int((window == lay.BOA).nonzero()[0])
    img = jd3p_decode(ctx, window[:boa], steps=4, variant="released", generator=g)
    assert img.info["tau"] == 0.0
    ctx.extend(img.window)
    act = jd3p_decode(ctx, window[boa:], steps=3, variant="released", eoa_freeze=True, generator=g, tau0=0.0)
    assert torch.equal(r.window, torch.cat([img.window, act.window]))


def _obs(rng, text):
    return Observation(images={"rgb_static": rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                               "rgb_gripper": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)},
                       proprio=np.zeros(15), instruction=text)


def test_policy_act_batch_equals_act():
    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, binary_gripper=True)
    ep = EpisodeSpec(suite="calvin", split="D", episode_id="0", index=0, task="t", subtasks=("t",), seed=0)
    p = make_policy("udvla", steps=4, dtype="float64", temperature=0.0)
    p.reset(ep, spec)
    rng = np.random.default_rng(1)
    obs = [_obs(rng, t) for t in TEXTS[:3]]
    one = [p.act(o) for o in obs]
    wins = [p.last_window]
    many = p.act_batch(obs)
    assert all(np.array_equal(a, b) for a, b in zip(one, many))
    assert torch.equal(p.last_windows[-1], wins[-1]) and p.last_info["batch"] == 3


def test_bf16_weights_option():
    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, binary_gripper=True)
    ep = EpisodeSpec(suite="calvin", split="D", episode_id="0", index=0, task="t", subtasks=("t",), seed=0)
    p = make_policy("udvla", steps=2, dtype="bf16")
    p.reset(ep, spec)
    assert p.backbone.dtype == torch.bfloat16 and p.config()["resolved"]["dtype"] == "bfloat16"
    a = spec.validate(p.act(_obs(np.random.default_rng(2), "open the drawer")))
    assert a.shape == (10, 7) and np.isfinite(a).all()


def test_released_size_builds_on_meta():
    """The benchmark's --size released model: the real Emu3 8B shape, built without memory (meta device)."""
    from vla_bench.adapters.udvla.backbone import text_config
    from vla_bench.adapters.udvla.layout import calvin_layout

    lay = calvin_layout()
    lm = build_lm(text_config(lay), empty=True)
    n = sum(p.numel() for p in lm.parameters())
    assert lay.vocab_size == 184622 and 8.4e9 < n < 8.6e9
    assert tuple(lm.lm_head.weight.shape) == (184622, 4096)


def test_sessions_of_one_udvla_policy_batch_through_act_many_and_equal_separate_calls():
    """Four concurrent episodes, one model: the PerSession adapter's act_batch runs one batched decode
    (act_many) and each session gets what its own call gives; each keeps its own last window."""
    from vla_bench.policy import Session, as_policy

    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, binary_gripper=True)
    base = make_policy("udvla", suite="calvin", steps=4, dtype="float64", temperature=0.0)
    served = as_policy(base, "udvla")
    rng = np.random.default_rng(7)
    obs = [_obs(rng, t) for t in ("open the drawer", "lift the red block", "push the button", "")]
    sessions = []
    for i in range(4):
        ep = EpisodeSpec(suite="calvin", split="D", episode_id=str(i), index=i, task="t", subtasks=("t",), seed=0)
        s = Session.start(ep, spec, f"s{i}:")
        served.reset(s)
        sessions.append(s)
    calls = []
    orig = type(base).generate_batch

    def counting(self, prefixes):
        calls.append(len(prefixes))
        return orig(self, prefixes)

    type(base).generate_batch = counting
    try:
        many = served.act_batch(sessions, obs)
    finally:
        type(base).generate_batch = orig
    assert calls == [4]
    for s, o, a in zip(sessions, obs, many):
        alone = served.act_batch([s], [o])[0]
        assert np.array_equal(a, alone)
    windows = [s.state["policy"].last_window for s in sessions]
    assert not all(np.array_equal(windows[0], w) for w in windows[1:])
