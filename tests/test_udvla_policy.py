"""UDVLAPolicy end to end on fake observations of the CALVIN camera sizes (no simulator)."""
import numpy as np
import pytest
import torch

from vla_bench.registry import make_policy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

pytestmark = pytest.mark.udvla

CALVIN_SPEC = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6,
                         gripper_convention="+1 open, -1 close", binary_gripper=True)



def _episode(suite="calvin"):
    return EpisodeSpec(suite=suite, split="D", episode_id="0", index=0, task="open_drawer",
                       subtasks=("open_drawer",), seed=0)


def _obs(rng, instruction="open the drawer"):
    return Observation(images={"rgb_static": rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                               "rgb_gripper": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)},
                       proprio=np.zeros(15), instruction=instruction)


@pytest.fixture(scope="module")
def policy():
    p = make_policy("udvla", steps=6)
    p.reset(_episode(), CALVIN_SPEC)
    return p


def test_tiny_policy_chunks_every_call(policy):
    rng = np.random.default_rng(0)
    for i in range(3):
        chunk = CALVIN_SPEC.validate(policy.act(_obs(rng, ["open the drawer", "lift the red block", ""][i])))
        assert chunk.shape == (10, 7) and np.isin(chunk[:, 6], (-1.0, 1.0)).all()
        assert policy.last_info["forwards"] <= 6
    fut = policy.future_images()
    assert fut["rgb_static"].shape == (40, 40, 3) and fut["rgb_gripper"].shape == (16, 16, 3)
    assert fut["rgb_static"].dtype == np.uint8
    cfg = policy.config()
    assert cfg["resolved"]["mask"] == "token_level" and cfg["resolved"]["kv_cache"] is True


def test_same_seed_same_chunk_and_decoders(policy):
    obs = _obs(np.random.default_rng(1))
    a, b = policy.act(obs), policy.act(obs)
    w = policy.last_window.clone()
    policy.act(obs)
    assert np.array_equal(a, b) and torch.equal(w, policy.last_window)
    ar = make_policy("udvla", decoder="id", steps=4)
    ar.reset(_episode(), CALVIN_SPEC)
    assert ar.act(obs).shape == (10, 7)


def test_bad_inputs_are_named(policy):
    obs = _obs(np.random.default_rng(2))
    del obs.images["rgb_gripper"]
    with pytest.raises(VlaBenchError, match="rgb_gripper"):
        policy.act(obs)
    with pytest.raises(VlaBenchError, match="decoder"):
        make_policy("udvla", decoder="beam")
    with pytest.raises(VlaBenchError, match="dimensions"):
        make_policy("udvla").reset(_episode(), ActionSpec(dim=6, low=(-1.0,) * 6, high=(1.0,) * 6))


def test_single_camera_suite_rebuilds_tiny_layout():
    p = make_policy("udvla", steps=4)
    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, binary_gripper=True)
    p.reset(_episode("simpler"), spec)
    assert len(p.layout.views) == 1
    obs = Observation(images={"3rd_view_camera": np.zeros((480, 640, 3), np.uint8)}, proprio=np.zeros(7),
                      instruction="put the spoon on the towel")
    assert spec.validate(p.act(obs)).shape == (10, 7)


def test_bundle_checkpoint_reloads_same_actions(tmp_path, policy):
    from vla_bench.adapters.udvla.checkpoint import save_bundle

    save_bundle(tmp_path / "ck", policy.backbone, {"chunk": 10}, normalizer=policy.normalizer,
                fast=policy.fast, vq=policy.vq)
    again = make_policy("udvla", checkpoint=str(tmp_path / "ck"), steps=6)
    again.reset(_episode(), CALVIN_SPEC)
    assert again.kind == "bundle" and again.config()["resolved"]["kv_cache"] is True
    obs = _obs(np.random.default_rng(3))
    assert np.array_equal(policy.act(obs), again.act(obs))
    assert torch.equal(policy.last_window, again.last_window)


def test_released_layout_checkpoint_through_the_policy(tmp_path):
    """A tiny checkpoint in the released layout (config.json + shards) + an HF-format Emu3 VQ-VAE folder."""
    from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
    from vla_bench.adapters.udvla.checkpoint import write_released
    from vla_bench.adapters.udvla.layout import TokenLayout
    from vla_bench.adapters.udvla.vq import Emu3ImageTokenizer

    from vla_bench.adapters.udvla.text import byte_ranks, write_emu3_tokenizer

    lay = TokenLayout(base=2304, codebook=32, fast_vocab=2048)          # CALVIN grids, small vocab
    write_released(tmp_path / "ck", Backbone(build_lm(tiny_config(lay), seed=0), lay), shards=2)
    ranks = byte_ranks()
    ranks.update({m: 256 + i for i, m in enumerate([b"op", b"en", b"open", b" the", b"dr", b"drawer"])})
    write_emu3_tokenizer(tmp_path / "ck", ranks, lay.codebook)         # emu3.tiktoken in the checkpoint folder
    Emu3ImageTokenizer.tiny(codebook_size=32).vq.save_pretrained(tmp_path / "vq")
    try:
        p = make_policy("udvla", checkpoint=str(tmp_path / "ck"), fast_tokenizer="fast-plus",
                        vq=str(tmp_path / "vq"), steps=3)
    except VlaBenchError as exc:
        if "fast-plus" in str(exc):
            pytest.skip(f"fast-plus asset pack not available: {exc}")
        raise
    r = p.config()["resolved"]
    assert (p.kind, r["variant"], r["mask"], r["kv_cache"]) == ("released", "released", "released", False)
    assert p.layout.gen_len == 817 and r["tokenizer"].startswith("emu3-tiktoken")
    assert p.layout.header_ids() == [9, 15, 16, 17, 20]                  # CALVIN's released set '1*025'
    p.reset(_episode(), CALVIN_SPEC)
    prefix = p.encode_observation(_obs(np.random.default_rng(4), "open the drawer")).tolist()
    text = p.text_tokenizer.encode("open the drawer")
    assert text[:2] == [ranks[b"open"], ranks[b" the"]] and len(text) < len("open the drawer")
    assert prefix[:1 + len(text)] == [lay.BOS, *text] and len(prefix) == 1 + len(text) + 747
    chunk = CALVIN_SPEC.validate(p.act(_obs(np.random.default_rng(4))))
    assert chunk.shape == (10, 7) and p.last_info["forwards"] == 3
    assert p.future_images()["rgb_static"].shape == (200, 200, 3)
    with pytest.raises(VlaBenchError, match="fast_tokenizer"):
        make_policy("udvla", checkpoint=str(tmp_path / "ck"))
    # released per-suite defaults (steps 72, ID 64+28) when no option fixes them; ID and bytes on request
    d = make_policy("udvla", checkpoint=str(tmp_path / "ck"), fast_tokenizer="fast-plus", vq=str(tmp_path / "vq"),
                    tokenizer="bytes", decoder="id")
    rd = d.config()["resolved"]
    assert (rd["steps"], rd["id_steps"], rd["chunk"], rd["tokenizer"]) == (72, [64, 28], 10, "bytes")
    for f in ("emu3.tiktoken", "emu3_vision_tokens.txt"):
        (tmp_path / "ck" / f).unlink()
    with pytest.raises(VlaBenchError, match="tiktoken"):
        make_policy("udvla", checkpoint=str(tmp_path / "ck"), fast_tokenizer="fast-plus", vq=str(tmp_path / "vq"))


def test_on_decode_failure_hold_stops_the_arm_only_for_fallback_chunks(monkeypatch):
    obs = _obs(np.random.default_rng(2))
    released = make_policy("udvla", steps=4)
    hold = make_policy("udvla", steps=4, on_decode_failure="hold")
    for p in (released, hold):
        p.reset(_episode(), CALVIN_SPEC)
    chunk = np.tile(np.linspace(-0.5, 0.5, 7), (10, 1))
    chunk[:, 6] = 0.9

    def good(self, tokens, *a, **k):  # a clean decode
        self.last_decode_ok, self.last_decode_fallback = True, False
        return chunk.copy()

    def broken(self, tokens, *a, **k):  # what the released decode does with an undecodable string
        self.last_decode_ok, self.last_decode_fallback = False, True
        return np.zeros((10, 7))

    fast_cls = type(hold.fast)
    monkeypatch.setattr(fast_cls, "decode", good)
    before = hold.act(obs)  # the model's own decode: both options give the same chunk
    assert np.array_equal(before, released.act(obs)) and not hold.last_info["fast_fallback"]
    monkeypatch.setattr(fast_cls, "decode", broken)
    held, moved = hold.act(obs), released.act(obs)
    assert hold.last_info["fast_fallback"] and released.last_info["fast_fallback"]
    # hold: no arm motion, the last executed gripper command kept
    assert np.abs(held[:, :6]).max() == 0.0 and (held[:, 6] == before[-1, 6]).all()
    # released: the zero chunk unnormalised (the midpoint of q01/q99), as the released decode executes it
    assert np.allclose(moved[:, :6], released.normalizer.unnormalize(np.zeros((10, 7)))[:, :6])
    assert np.abs(moved[:, :6] - held[:, :6]).max() > 0
    with pytest.raises(VlaBenchError, match="on_decode_failure"):
        make_policy("udvla", on_decode_failure="skip")
    absolute = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, mode="absolute")
    with pytest.raises(VlaBenchError, match="relative"):
        make_policy("udvla", steps=4, on_decode_failure="hold").reset(_episode(), absolute)


def test_bundle_reads_its_training_cameras_unflipped_on_libero(tmp_path, policy):
    """A bundle trained here saw the env's frames as given, in its config's camera order: on LIBERO it must not
    get the release's 180-degree flip nor the preset's camera order."""
    from vla_bench.adapters.udvla.checkpoint import save_bundle

    cams = ["robot0_eye_in_hand_image", "agentview_image"]
    save_bundle(tmp_path / "ck", policy.backbone, {"chunk": 10, "train_config": {"cameras": cams}},
                normalizer=policy.normalizer, fast=policy.fast, vq=policy.vq)
    b = make_policy("udvla", checkpoint=str(tmp_path / "ck"), steps=6)
    spec = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6,
                      gripper_convention="-1 open, +1 close", binary_gripper=True)
    b.reset(_episode("libero"), spec)
    rng = np.random.default_rng(5)
    frames = {k: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for k in cams}
    obs = Observation(images=frames, proprio=np.zeros(8), instruction="turn on the stove")
    assert b.image_keys == tuple(cams) and not b.rotate180
    got = b._images(obs)
    assert [g.tobytes() for g in got] == [frames[k].tobytes() for k in cams]
    # the released preset still flips LIBERO's frames
    r = make_policy("udvla", steps=6, suite="libero")
    assert r.settings.rotate180 and r.kind != "bundle" and r.rotate180
