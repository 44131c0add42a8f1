"""Released per-suite settings, the suite taken from the episode, and SimplerEnv's rotation conversion."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vla_bench.adapters.udvla.actions import axangle_to_maniskill3, bridge_to_simpler, rpy_to_axangle
from vla_bench.adapters.udvla.settings import PRESETS, SOURCES, settings_for
from vla_bench.registry import make_policy
from vla_bench.types import ActionSpec, EpisodeSpec, Observation, VlaBenchError

pytestmark = pytest.mark.udvla

SPEC7 = ActionSpec(dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, gripper_index=6, binary_gripper=True)


def _episode(suite):
    return EpisodeSpec(suite=suite, split="x", episode_id="0", index=0, task="t", subtasks=("t",), seed=0)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_presets_follow_the_release():
    assert settings_for("calvin").steps == 72 and (settings_for("calvin").id_image_steps,
                                                   settings_for("calvin").id_action_steps) == (64, 28)
    lib = settings_for("libero_spatial")
    assert (lib.suite, lib.steps, lib.id_image_steps, lib.id_action_steps, lib.rotate180) == ("libero", 72, 64, 24, True)
    assert settings_for("libero-96").steps == 96
    sim = settings_for("simpler")
    assert (sim.steps, sim.chunk, sim.action_len, sim.views, sim.gripper_threshold) == (
        128, 10, 72, (("static", 25, 25),), 0.5)
    assert (settings_for("simpler-t5").steps, settings_for("simpler-t5").chunk) == (96, 5)
    assert settings_for(None) is PRESETS["calvin"]
    with pytest.raises(VlaBenchError, match="unknown suite"):
        settings_for("metaworld")
    assert {"steps", "id_steps", "chunk", "action_len", "rotation"} <= set(SOURCES)


def test_known_rotations():
    # released: transforms3d euler2axangle(roll, pitch, yaw), static xyz: R = Rz(yaw) Ry(pitch) Rx(roll)
    assert np.allclose(rpy_to_axangle([0.3, 0, 0]), [0.3, 0, 0])
    assert np.allclose(rpy_to_axangle([0, 0, -0.5]), [0, 0, -0.5])
    # roll 90 then yaw 90 = 120 degrees about (1, 1, 1)
    assert np.allclose(rpy_to_axangle([np.pi / 2, 0, np.pi / 2]), np.full(3, 2 * np.pi / 3 / np.sqrt(3)))
    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-0.6, 0.6, (20, 3)):
        v = rpy_to_axangle(rpy)
        want = _rz(rpy[2]) @ _ry(rpy[1]) @ _rx(rpy[0])
        assert np.allclose(Rotation.from_rotvec(v).as_matrix(), want)
        # ManiSkill3's delta rotation: euler_angles_to_matrix(e, "XYZ") = Rx(e0) Ry(e1) Rz(e2), the same rotation
        e = axangle_to_maniskill3(v)
        assert np.allclose(_rx(e[0]) @ _ry(e[1]) @ _rz(e[2]), want)
    euler = pytest.importorskip("transforms3d.euler")
    for rpy in rng.uniform(-0.6, 0.6, (5, 3)):
        ax, ang = euler.euler2axangle(*rpy)
        assert np.allclose(rpy_to_axangle(rpy), np.asarray(ax) * ang)


def test_bridge_chunk_conversion():
    a = np.array([[0.01, -0.02, 0.03, 0.1, 0.0, 0.0, 0.7], [0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.3]])
    ms3 = bridge_to_simpler(a)
    assert np.allclose(ms3[:, :3], a[:, :3]) and ms3[:, 6].tolist() == [1.0, -1.0]
    assert np.allclose(ms3[:, 3:6], [[0.1, 0, 0], [0, 0, 0.2]])          # single-axis: all conventions agree
    ax = bridge_to_simpler(a, target="axangle")
    assert np.allclose(ax[:, 3:6], rpy_to_axangle(a[:, 3:6]))
    with pytest.raises(VlaBenchError, match="target"):
        bridge_to_simpler(a, target="quat")


def test_suite_from_the_episode_unless_the_option_says():
    p = make_policy("udvla", steps=3)
    p.reset(_episode("libero"), SPEC7)
    r = p.config()["resolved"]
    assert r["suite"] == "libero" and p.image_keys == ("agentview", "wrist") and p.normalizer.q99[2] == 0.937125
    p.reset(_episode("simpler"), SPEC7)
    assert p.config()["resolved"]["suite"] == "simpler" and len(p.layout.views) == 1
    q = make_policy("udvla", steps=3, suite="calvin")
    q.reset(_episode("libero"), SPEC7)
    assert q.config()["resolved"]["suite"] == "calvin" and q.image_keys == ("rgb_static", "rgb_gripper")


def test_released_checkpoint_layout_follows_the_episode_suite(tmp_path):
    from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
    from vla_bench.adapters.udvla.checkpoint import write_released
    from vla_bench.adapters.udvla.layout import TokenLayout
    from vla_bench.adapters.udvla.vq import Emu3ImageTokenizer

    lay = TokenLayout(base=2304, codebook=32, fast_vocab=2048)
    write_released(tmp_path / "ck", Backbone(build_lm(tiny_config(lay), seed=0), lay))
    Emu3ImageTokenizer.tiny(codebook_size=32).vq.save_pretrained(tmp_path / "vq")
    try:
        p = make_policy("udvla", checkpoint=str(tmp_path / "ck"), fast_tokenizer="fast-plus",
                        vq=str(tmp_path / "vq"), tokenizer="bytes")
    except VlaBenchError as exc:
        if "fast-plus" in str(exc):
            pytest.skip(f"fast-plus asset pack not available: {exc}")
        raise
    p.reset(_episode("simpler"), SPEC7)
    r = p.config()["resolved"]
    assert (p.layout.gen_len, p.layout.action_len, r["steps"], r["chunk"]) == (708, 72, 128, 10)
    assert p.layout.header_ids() == [9, 15, 16, 17, 18, 19, 20, 21]    # '*0123456'
    p.reset(_episode("libero_goal"), SPEC7)
    assert (p.layout.gen_len, p.config()["resolved"]["steps"], p.config()["resolved"]["id_steps"]) == (817, 72, [64, 24])
    assert p.settings.rotate180


def test_simpler_actions_are_converted(tmp_path):
    obs = Observation(images={"3rd_view_camera": np.random.default_rng(0).integers(0, 256, (64, 80, 3), np.uint8)},
                      proprio=np.zeros(7), instruction="put the spoon on the towel")
    out = {}
    for rot in ("rpy", "maniskill3", "axangle"):
        p = make_policy("udvla", steps=3, rotation=rot)
        p.reset(_episode("simpler"), SPEC7)
        out[rot] = p.act(obs)
    assert np.array_equal(out["rpy"][:, [0, 1, 2, 6]], out["maniskill3"][:, [0, 1, 2, 6]])
    assert np.allclose(out["axangle"][:, 3:6], rpy_to_axangle(out["rpy"][:, 3:6]))
    assert np.allclose(out["maniskill3"][:, 3:6], axangle_to_maniskill3(rpy_to_axangle(out["rpy"][:, 3:6])))
    assert np.isin(out["rpy"][:, 6], (-1.0, 1.0)).all()


def test_docs_table_matches_the_presets():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "udvla.md").read_text()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:5]]
            for line in doc.splitlines() if line.startswith("| ") and line.count("|") >= 6}
    cal, lib, sim = PRESETS["calvin"], PRESETS["libero"], PRESETS["simpler"]
    steps = rows["JD3P steps T"]
    assert steps[0] == str(cal.steps) and steps[1].startswith(str(lib.steps)) and steps[2].startswith(str(sim.steps))
    assert f"libero-96`: {PRESETS['libero-96'].steps}" in steps[1] and f"simpler-t5`: {PRESETS['simpler-t5'].steps}" in steps[2]
    ids = rows["ID (two-stage) steps"]
    assert ids[0] == f"{cal.id_image_steps} + {cal.id_action_steps}" and ids[1] == f"{lib.id_image_steps} + {lib.id_action_steps}"
    assert [c.split()[0] for c in rows["action window (BOA + slots)"]] == [str(s.action_len) for s in (cal, lib, sim)]
    assert [c.split()[0] for c in rows["action chunk T (FAST horizon)"]] == [str(s.chunk) for s in (cal, lib, sim)]
    assert [c.strip("`").split("`")[0] for c in rows["FAST tokenizer"]] == [s.fast_tokenizer for s in (cal, lib, sim)]
