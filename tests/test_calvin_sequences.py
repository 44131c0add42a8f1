"""The official CALVIN sequence generator: spec §6.3-6.7 self-checks, caching, RNG hygiene."""
import hashlib
import json
from collections import Counter

import numpy as np
import pytest

from vla_bench.suites.calvin import sequences as S
from vla_bench.types import VlaBenchError

FIRST5 = """\
{"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left", "blue_block": "table", "pink_block": "slider_right", "grasped": 0}  ["rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider", "turn_off_lightbulb"]
{"led": 1, "lightbulb": 1, "slider": "right", "drawer": "open", "red_block": "slider_right", "blue_block": "table", "pink_block": "slider_left", "grasped": 0}  ["turn_off_led", "push_into_drawer", "lift_blue_block_drawer", "place_in_slider", "close_drawer"]
{"led": 0, "lightbulb": 1, "slider": "right", "drawer": "closed", "red_block": "table", "blue_block": "slider_right", "pink_block": "slider_left", "grasped": 0}  ["lift_pink_block_slider", "place_in_slider", "open_drawer", "rotate_red_block_right", "lift_red_block_table"]
{"led": 1, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "slider_right", "blue_block": "table", "pink_block": "table", "grasped": 0}  ["rotate_blue_block_right", "lift_pink_block_table", "place_in_slider", "move_slider_left", "open_drawer"]
{"led": 1, "lightbulb": 0, "slider": "left", "drawer": "closed", "red_block": "slider_right", "blue_block": "table", "pink_block": "table", "grasped": 0}  ["open_drawer", "lift_pink_block_table", "place_in_slider", "turn_on_lightbulb", "rotate_blue_block_left"]"""

SCENE_OBS_1 = [0.28, 0.22, 0.0, 0.088, 1.0, 1.0, -0.240851662, 0.0924044687, 0.460990009, 0.0, 0.0,
               1.8859410064104645, 0.229995412, -0.11999514, 0.45999001, 0.0, 0.0, 1.488143437705632,
               0.070341633, 0.0924044687, 0.460990009, 0.0, 0.0, 1.4683986863194542]
SCENE_OBS_4 = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.070341633, 0.0924044687, 0.460990009, 0.0, 0.0, 1.33483418109064,
               0.0500000896, -0.120000177, 0.459990009, 0.0, 0.0, 1.9468579836204083, 0.229995412, -0.11999514,
               0.45999001, 0.0, 0.0, 1.373665728548921]


@pytest.fixture(scope="module")
def pairs():
    return S.official_sequences()  # generated (~25 s) on the first run, then loaded from the verified cache


def test_initial_conditions():
    conds = S.initial_conditions()
    assert len(conds) == 192
    assert conds[0] == {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
                        "blue_block": "table", "pink_block": "slider_right", "grasped": 0}
    assert [conds[11][k] for k in ("red_block", "blue_block", "pink_block")] == ["slider_left", "slider_right", "table"]
    assert list(conds[191].values()) == [1, 1, "left", "open", "slider_left", "slider_right", "table", 0]


def test_fnv1_seed_vectors():
    assert S.fnv1_32("test") == 3910690890
    seeds = {"dict_values([1, 1, 'left', 'open', 'slider_left', 'table', 'slider_right', 0])": 2138410836,
             "dict_values([0, 1, 'right', 'closed', 'table', 'slider_right', 'slider_left', 0])": 4009425464,
             "dict_values([0, 0, 'right', 'closed', 'table', 'slider_right', 'slider_left', 0])": 951001851}
    for text, seed in seeds.items():
        assert S.fnv1_32(text) == seed
    with pytest.raises(VlaBenchError, match="plain int/str"):
        S.condition_seed({**S.initial_conditions()[0], "led": np.int64(0)})


def test_first_choice_indices_match_appendix_a():
    for seed, expected in ((0, [11, 20, 25, 17, 2]), (1, [14, 19, 3, 27, 32]), (191, [9, 32, 17, 11, 13])):
        assert np.random.RandomState(seed).permutation(34)[:5].tolist() == expected


def test_official_sequences_hash_and_first_pairs(pairs):
    assert len(pairs) == 1000
    text = S.sequences_text(pairs)
    assert hashlib.sha256(text.encode()).hexdigest() == S.SEQUENCES_SHA256
    for line, (cond, chain) in zip(FIRST5.splitlines(), pairs):
        c, seq = line.split("  ")
        assert json.loads(c) == cond and list(cond) == list(S.KEYS) and json.loads(seq) == list(chain)
    assert len({c for _, c in pairs}) == 997
    freq = Counter(t for _, c in pairs for t in c)
    assert freq["place_in_slider"] == 398 and freq["lift_pink_block_drawer"] == 17 and len(freq) == 34
    assert Counter(c[0] for _, c in pairs).most_common(1) == [("open_drawer", 115)]


def test_scene_obs_from_conditions(pairs):
    assert S.condition_to_obs(pairs[0][0])[1].tolist() == SCENE_OBS_1
    assert S.condition_to_obs(pairs[3][0])[1].tolist() == SCENE_OBS_4
    assert S.scene_obs_matrix_sha256(pairs) == S.SCENE_OBS_SHA256
    robot_obs, _ = S.condition_to_obs(pairs[0][0])
    assert robot_obs.tolist() == list(S.ROBOT_OBS)


def test_global_rng_untouched(pairs):
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    S.condition_to_obs(pairs[5][0])
    S.generate(5)
    assert np.array_equal(np.random.get_state()[1], before)


def test_generation_is_stable_and_cache_is_verified(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    first = S.generate(12)
    assert S.generate(12) == first  # same draws in a second run
    assert sorted(json.dumps(c) for c, _ in first) == sorted(json.dumps(c) for c in S.initial_conditions()[:12])
    S.official_sequences.cache_clear()
    try:
        got = S.official_sequences(12)
        path = S.cache_path(12)
        assert path.exists() and [list(s) for _, s in got] == [s for _, s in first]
        data = json.loads(path.read_text())
        assert data["lines"][0] != data["lines"][1]
        data["lines"][0] = data["lines"][1]  # tamper: the stored hash no longer matches
        path.write_text(json.dumps(data))
        S.official_sequences.cache_clear()
        assert [list(s) for _, s in S.official_sequences(12)] == [s for _, s in first]
        assert json.loads(path.read_text())["lines"] == [S.sequences_text([p]) for p in first]
    finally:
        S.official_sequences.cache_clear()


def test_bad_condition():
    with pytest.raises(VlaBenchError, match="keys"):
        S.condition_to_obs({"led": 0})
    with pytest.raises(VlaBenchError, match="slider"):
        S.condition_to_obs({**S.initial_conditions()[0], "slider": "middle"})
