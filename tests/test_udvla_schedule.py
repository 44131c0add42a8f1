"""JD3P's reveal schedule against the release's ``denoise`` arithmetic (issue #27 part 2), the decoding knobs
(part 1) and the released-variant action ids of a bundle (part 3)."""
import math

import numpy as np
import pytest
import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.context import ACTION, IMAGE, PrefixContext, id_sets
from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
from vla_bench.adapters.udvla.jd3p import JD3PState, jd3p_decode
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, tiny_layout
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.udvla


def release_reveal_counts(L: int, T: int, n_unknown: int) -> list[int]:
    """A re-statement of the release's reveal arithmetic, per step: ``ratio = (step + 1) / total_steps``
    (reference/RoboVLMs/eval/calvin/model_wrapper_emu_dis.py, the JD3P loop at lines 710-711), ``mask_ratio =
    cosine_schedule(ratio) = cos(ratio * pi / 2)`` (reference/Emu3/emu3/sampling.py line 39), ``mask_len =
    floor(seq_len * mask_ratio)`` clamped to ``max(1, min(unknown - 1, mask_len))`` (``denoise``, lines
    918-926; seq_len = L counts the pre-filled slots). The tokens that stay unmasked are revealed."""
    out = []
    for step in range(T):
        ratio = 1.0 * (step + 1) / T
        mask_len = math.floor(L * math.cos(ratio * math.pi * 0.5))
        mask_len = max(1, min(n_unknown - 1, mask_len))
        out.append(n_unknown - mask_len)
        n_unknown = mask_len
    return out


def _window(lay, n_image: int, n_action: int) -> torch.Tensor:
    """A gen window of any size: BOI [image slots] EOI BOA [action slots] (3 pre-filled slots)."""
    return torch.tensor([lay.BOI] + [lay.MASK] * n_image + [lay.EOI, lay.BOA] + [lay.MASK] * n_action)


class _Stub:
    """A stub model: seeded random logits over a few allowed ids per kind, no EOA (so no EOA rule acts)."""

    def __init__(self, lay, seed: int = 0) -> None:
        self.g = torch.Generator().manual_seed(seed)
        lo, _ = lay.action_id_range
        self.ids = {IMAGE: torch.arange(lay.code_start, lay.code_start + 7), ACTION: torch.arange(lo, lo + 5)}

    def __call__(self, rows, kind):
        return torch.randn(len(rows), len(self.ids[kind]), generator=self.g), self.ids[kind]


def _run_stub(lay, window, T, **kw):
    st = JD3PState(lay, window, T, seed=0, **kw)
    stub = _Stub(lay)
    while (inp := st.input_window()) is not None:
        st.update(torch.zeros(len(inp), 1), stub)
    return st.result()


LAY = tiny_layout(fast_vocab=64, codebook=32, static=(3, 3), gripper=(2, 2), action_len=16)


@pytest.mark.parametrize("n_image,n_action,T", [(744, 70, 72),   # CALVIN's 817-slot window, 72 steps
                                                (97, 45, 24),    # the ablation's 145-slot window, 24 steps
                                                (12, 5, 24)])    # fewer slots than steps: the clamp at 1 acts
def test_release_schedule_matches_the_release(n_image, n_action, T):
    window = _window(LAY, n_image, n_action)
    L, n_unknown = len(window), n_image + n_action
    want = release_reveal_counts(L, T, n_unknown)
    r = _run_stub(LAY, window, T, variant="released")               # the released loop, schedule=release
    assert r.info["schedule"] == "release" and r.info["committed_per_step"] == want
    assert r.forwards == T == len(want)                               # every forward runs
    assert r.info["from_last_sample"] == 1                            # the slot kept masked: the last sample's
    assert not (r.window == LAY.MASK).any()
    # the paper loop under schedule=release: the same counts, except that its last step commits the last slot
    p = _run_stub(LAY, window, T, variant="paper", schedule="release", temperature=0.0)
    assert p.forwards == T and p.info["committed_per_step"] == want[:-1] + [want[-1] + 1]
    assert not (p.window == LAY.MASK).any()


def test_schedule_case_ablation_window():
    """The per-step reveal counts of the ablation window (L = 145, T = 24): release vs literal."""
    window = _window(LAY, 97, 45)
    rel = _run_stub(LAY, window, 24, variant="released").info["committed_per_step"]
    lit = _run_stub(LAY, window, 24, variant="paper", temperature=0.0)
    assert rel == release_reveal_counts(145, 24, 142)
    assert len(rel) == 24 and max(rel) <= 10 and min(rel) >= 1
    per = lit.info["committed_per_step"]
    assert lit.info["schedule"] == "literal" and sum(per) == 142
    assert lit.forwards < 24 and max(per) > 10                        # the literal schedule ends early


def test_release_schedule_real_model_forwards_equal_T():
    bb = Backbone(build_lm(tiny_config(LAY), seed=1, dtype=torch.float64), LAY)
    prefix = torch.tensor(LAY.prefix(ByteTextTokenizer().encode("open the drawer"), [[1] * 9, [2] * 4]))
    window = torch.tensor(LAY.masked_frame() + LAY.masked_action_window())
    L, n = len(window), int((window == LAY.MASK).sum())
    for T in (6, 30):  # 30 > the masked slots
        for kw in ({"variant": "released"}, {"variant": "paper", "schedule": "release", "after_eoa": "compete"}):
            r = jd3p_decode(PrefixContext(bb, prefix, "token_level"), window, steps=T, seed=0, **kw)
            assert r.forwards == T, kw
            want = release_reveal_counts(L, T, n)
            got = r.info["committed_per_step"]
            assert got[:-1] == want[:-1], kw


def test_policy_records_the_decoding_settings_and_stats():
    from vla_bench.adapters.udvla.policy import UDVLAPolicy
    from vla_bench.types import ActionSpec, EpisodeSpec, Observation

    rng = np.random.default_rng(0)
    obs = Observation(images={"rgb_static": rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                              "rgb_gripper": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)},
                      proprio=np.zeros(15), instruction="open the drawer")
    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6)
    ep = EpisodeSpec(suite="calvin", split="D_D", episode_id="e", index=0, task="t", subtasks=(), seed=0)
    defaults = {"jd3p": (1.0, "literal", "max", "freeze"), "id": (1.0, "literal", "max", "freeze"),
                "ar": (0.0, None, None, None), "jacobi": (0.0, None, None, None)}
    for dec, (temp, sched, conf, after) in defaults.items():
        p = UDVLAPolicy(decoder=dec, steps=4, dtype="float64")
        d = p.config()["resolved"]["decoding"]
        assert (d["temperature"], d["schedule"], d["confidence"], d["after_eoa"]) == (temp, sched, conf, after)
        p.reset(ep, spec)
        p.act(obs)
        info = p.last_info
        assert info["decoding"] == d and len(info["committed_per_step"]) >= 1
        assert {"forwards", "eoa_step", "after_eoa_commits", "max_committed_per_step"} <= set(info)
    p = UDVLAPolicy(steps=5, dtype="float64", schedule="release", after_eoa="compete")
    p.reset(ep, spec)
    p.act(obs)
    assert p.last_info["forwards"] == 5 and len(p.last_info["committed_per_step"]) == 5
    r = UDVLAPolicy(steps=3, dtype="float64", variant="released").config()["resolved"]["decoding"]
    assert (r["schedule"], r["confidence"], r["after_eoa"], r["noise"]) == ("release", "committed", "compete", 1.0)
    with pytest.raises(VlaBenchError):
        UDVLAPolicy(steps=3, schedule="cosine")
    with pytest.raises(VlaBenchError):
        UDVLAPolicy(steps=3, decoder="ar", temperature=-1)


def test_knobs_change_what_they_say():
    bb = Backbone(build_lm(tiny_config(LAY), seed=1, dtype=torch.float64), LAY)
    prefix = torch.tensor(LAY.prefix(ByteTextTokenizer().encode("push the block"), [[3] * 9, [1] * 4]))
    window = torch.tensor(LAY.masked_frame() + LAY.masked_action_window())
    run = lambda **kw: jd3p_decode(PrefixContext(bb, prefix, "token_level"), window, steps=6, seed=0, **kw)
    # temperature 0: the committed token is the argmax, whatever the seed; confidence=committed then equals max
    a, b = run(temperature=0.0), jd3p_decode(PrefixContext(bb, prefix, "token_level"), window, steps=6, seed=9,
                                             temperature=0.0)
    assert torch.equal(a.window, b.window)
    assert torch.equal(run(temperature=0.0, confidence="committed").window, a.window)
    # the released loop at temperature 0 is deterministic up to the confidence noise; with noise 0 it is fixed
    r0 = [jd3p_decode(PrefixContext(bb, prefix, "token_level"), window, steps=6, seed=s, variant="released",
                      temperature=0.0, noise=0.0).window for s in (0, 1)]
    assert torch.equal(r0[0], r0[1])
    # defaults unchanged: the paper loop at temperature 1 with max-probability confidence
    assert torch.equal(run().window, run(temperature=1.0, confidence="max", schedule="literal",
                                         after_eoa="freeze").window)
    with pytest.raises(ValueError):
        run(after_eoa="drop")


def test_ar_and_jacobi_temperature():
    bb = Backbone(build_lm(tiny_config(LAY), seed=1, dtype=torch.float64), LAY)
    prefix = torch.tensor(LAY.prefix(ByteTextTokenizer().encode("lift it"), [[2] * 9, [0] * 4]))
    window = torch.tensor(LAY.masked_frame() + LAY.masked_action_window())
    ctx = lambda: PrefixContext(bb, prefix, "causal", use_cache=True)
    greedy = ar_decode(ctx(), window)
    assert greedy.info["temperature"] == 0.0 and torch.equal(greedy.window, ar_decode(ctx(), window, seed=5).window)
    hot = [ar_decode(ctx(), window, temperature=1.0, seed=s) for s in (0, 0, 1)]
    assert torch.equal(hot[0].window, hot[1].window) and not torch.equal(hot[0].window, hot[2].window)
    # Jacobi to its fixed point with the same per-position noise is the AR output
    jac = jacobi_decode(ctx(), window, max_iter=None, seed=0, temperature=1.0)
    assert torch.equal(jac.window, hot[0].window) and jac.positions == hot[0].positions
    assert sum(hot[0].info["committed_per_step"]) == sum(jac.info["committed_per_step"])
    # forced EOA: its step and nothing committed after it
    eoa = ar_decode(ctx(), window, eoa_at=3)
    assert eoa.info["eoa_step"] == int((window[:int((window == LAY.BOA).nonzero()[0])] == LAY.MASK).sum()) + 3
    assert eoa.info["after_eoa_commits"] == 0
    full = ar_decode(ctx(), window, eoa_at=3, stop_at_eoa=False)
    assert full.info["after_eoa_commits"] == int((window == LAY.MASK).sum()) - full.info["eoa_step"]


def test_id_stats_join_the_phases():
    bb = Backbone(build_lm(tiny_config(LAY), seed=1, dtype=torch.float64), LAY)
    prefix = torch.tensor(LAY.prefix(ByteTextTokenizer().encode("lift it"), [[2] * 9, [0] * 4]))
    window = torch.tensor(LAY.masked_frame() + LAY.masked_action_window())
    r = id_decode(PrefixContext(bb, prefix, "released", use_cache=False), window, 4, 3, seed=0, variant="released")
    assert r.info["after_eoa"] == "freeze" and r.info["schedule"] == "release"
    assert len(r.info["committed_per_step"]) == r.forwards == 4 + 3


def test_bundle_released_variant_has_no_byte_255_action_id():
    """Part 3: the released variant's extra action id (one below the FAST range) is byte token 255 in a
    bundle's layout (base = 256 + V_a): a bundle or tiny model never gets it, a released checkpoint does."""
    from vla_bench.adapters.udvla.policy import UDVLAPolicy

    p = UDVLAPolicy(steps=3, dtype="float64", variant="released")
    lo, _ = p.layout.action_id_range
    assert lo - 1 == 255 and p.layout.base == 256 + p.layout.fast_vocab     # the id below the range is byte 255
    assert not p.extra_action_id
    _, act = id_sets(p.layout, extra_action_id=p.extra_action_id)
    assert 255 not in act.tolist()
    _, act_rel = id_sets(p.layout, extra_action_id=True)
    assert 255 in act_rel.tolist()                                           # what it allowed before
    p.kind = "released"                                                      # a released checkpoint keeps it
    assert p.extra_action_id
