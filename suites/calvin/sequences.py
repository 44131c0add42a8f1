"""The official CALVIN evaluation sequences (spec §6.2-6.7): 192 initial conditions, 1000 chains of 5.

Reproduces upstream ``get_sequences`` exactly: per-condition sampling with NumPy's legacy MT19937 seeded by
the condition index, a symbolic validity check, a final seeded shuffle, and the FNV-1 seeded mapping from a
condition to ``robot_obs``/``scene_obs``. Uses private ``RandomState`` objects, so the caller's global NumPy
RNG is never touched. The result is cached in ``~/.cache/vla-bench/calvin/`` and verified by SHA-256 on load.
No simulator import.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from vla_bench.types import VlaBenchError

VERSION = "calvin-seq-v1"
SEQUENCES_SHA256 = "50f663f29f5340adde67880d98e25674f2ec9f6a74dcbaaea1899673d5d78be6"
SCENE_OBS_SHA256 = "1a25eaf9bb3f57459937b95423f2a673e277945064e5c09c9c7cb97b3ff87150"
NUM_SEQUENCES = 1000

KEYS = ("led", "lightbulb", "slider", "drawer", "red_block", "blue_block", "pink_block", "grasped")
BLOCKS = ("red", "blue", "pink")
SLIDER_SPOTS = ("slider_right", "slider_left")

# The exact sampling order of the 34 task names (spec §6.2; differs from upstream's category table).
TASK_ORDER = (
    "rotate_red_block_right", "rotate_red_block_left", "rotate_blue_block_right", "rotate_blue_block_left",
    "rotate_pink_block_right", "rotate_pink_block_left", "push_red_block_right", "push_red_block_left",
    "push_blue_block_right", "push_blue_block_left", "push_pink_block_right", "push_pink_block_left",
    "move_slider_left", "move_slider_right", "open_drawer", "close_drawer",
    "lift_red_block_table", "lift_red_block_slider", "lift_red_block_drawer",
    "lift_blue_block_table", "lift_blue_block_slider", "lift_blue_block_drawer",
    "lift_pink_block_table", "lift_pink_block_slider", "lift_pink_block_drawer",
    "place_in_slider", "place_in_drawer", "stack_block", "unstack_block",
    "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led", "push_into_drawer",
)

# Constant neutral robot_obs and scene-D spots (spec §6.7).
ROBOT_OBS = (0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
             -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0)
SLIDER_LEFT_POS = (-0.240851662, 0.0924044687, 0.460990009)
SLIDER_RIGHT_POS = (0.070341633, 0.0924044687, 0.460990009)
TABLE_SPOTS = ((0.0500000896, -0.120000177, 0.459990009), (0.229995412, -0.11999514, 0.45999001))
YAW_RANGE = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)


def _variants() -> dict[str, tuple[int, list[tuple[dict, dict]]]]:
    """task -> (category, [(condition, effect)]); a condition value is a value or a tuple of allowed ones."""
    t: dict[str, tuple[int, list[tuple[dict, dict]]]] = {}
    for b in BLOCKS:
        key = f"{b}_block"
        for side in ("right", "left"):
            t[f"rotate_{b}_block_{side}"] = (1, [({key: "table", "grasped": 0}, {key: "table"})])
            t[f"push_{b}_block_{side}"] = (1, [({key: "table", "grasped": 0}, {key: "table"})])
    t["move_slider_left"] = (2, [({"slider": "right", "grasped": 0}, {"slider": "left"})])
    t["move_slider_right"] = (2, [({"slider": "left", "grasped": 0}, {"slider": "right"})])
    t["open_drawer"] = (3, [({"drawer": "closed", "grasped": 0}, {"drawer": "open"})])
    t["close_drawer"] = (3, [({"drawer": "open", "grasped": 0}, {"drawer": "closed"})])
    for b in BLOCKS:
        key, grab = f"{b}_block", {f"{b}_block": "grasped", "grasped": 1}
        t[f"lift_{b}_block_table"] = (4, [({key: "table", "grasped": 0}, grab)])
        t[f"lift_{b}_block_slider"] = (5, [({key: "slider_left", "slider": "right", "grasped": 0}, grab),
                                           ({key: "slider_right", "slider": "left", "grasped": 0}, grab)])
        t[f"lift_{b}_block_drawer"] = (6, [({key: "drawer", "drawer": "open", "grasped": 0}, grab)])
    t["place_in_slider"] = (7, [({f"{b}_block": "grasped", "slider": s, "grasped": 1},
                                 {f"{b}_block": f"slider_{s}", "grasped": 0})
                                for b in BLOCKS for s in ("right", "left")])
    t["place_in_drawer"] = (7, [({f"{b}_block": "grasped", "drawer": "open", "grasped": 1},
                                 {f"{b}_block": "drawer", "grasped": 0}) for b in BLOCKS])
    pairs = [(x, y) for x in BLOCKS for y in BLOCKS if x != y]
    t["stack_block"] = (10, [({f"{x}_block": "grasped", f"{y}_block": "table", "grasped": 1},
                              {f"{x}_block": "stacked_top", f"{y}_block": "stacked_bottom", "grasped": 0})
                             for x, y in pairs])
    t["unstack_block"] = (11, [({f"{x}_block": "stacked_top", f"{y}_block": "stacked_bottom", "grasped": 0},
                                {f"{x}_block": "table", f"{y}_block": "table"}) for x, y in pairs])
    t["turn_on_lightbulb"] = (8, [({"lightbulb": 0, "grasped": 0}, {"lightbulb": 1})])
    t["turn_off_lightbulb"] = (8, [({"lightbulb": 1, "grasped": 0}, {"lightbulb": 0})])
    t["turn_on_led"] = (8, [({"led": 0, "grasped": 0}, {"led": 1})])
    t["turn_off_led"] = (8, [({"led": 1, "grasped": 0}, {"led": 0})])
    into = []
    for b in BLOCKS:
        o1, o2 = [o for o in BLOCKS if o != b]
        into.append(({f"{b}_block": "table", f"{o1}_block": SLIDER_SPOTS, f"{o2}_block": SLIDER_SPOTS,
                      "drawer": "open", "grasped": 0}, {f"{b}_block": "drawer", "grasped": 0}))
    t["push_into_drawer"] = (9, into)
    assert tuple(sorted(t)) == tuple(sorted(TASK_ORDER))
    return t


def _compile():
    """Variants as (index condition, index effect) over the 8-tuple state, for a fast validity check."""
    pos = {k: i for i, k in enumerate(KEYS)}
    out = []
    for name in TASK_ORDER:
        cat, variants = VARIANTS[name]
        comp = []
        for cond, eff in variants:
            c = tuple((pos[k], v if isinstance(v, tuple) else (v,)) for k, v in cond.items())
            e = tuple((pos[k], v) for k, v in eff.items())
            comp.append((c, e))
        out.append((cat, comp))
    return out


VARIANTS = _variants()
CATEGORY = {name: VARIANTS[name][0] for name in TASK_ORDER}
_COMPILED = _compile()


def check_sequence(state: tuple, task_indices) -> bool:
    """True if exactly one variant applies at every step and the 5 categories are distinct (spec §6.2)."""
    if len({_COMPILED[i][0] for i in task_indices}) != len(task_indices):
        return False
    for i in task_indices:
        nxt = None
        for cond, eff in _COMPILED[i][1]:
            if all(state[k] in allowed for k, allowed in cond):
                if nxt is not None:
                    return False
                s = list(state)
                for k, v in eff:
                    s[k] = v
                nxt = tuple(s)
        if nxt is None:
            return False
        state = nxt
    return True


def initial_conditions() -> list[dict]:
    """The 192 valid initial conditions in official order (spec §6.3)."""
    values = ((0, 1), (0, 1), ("right", "left"), ("closed", "open"),
              ("table", "slider_right", "slider_left"), ("table", "slider_right", "slider_left"),
              ("table", "slider_right", "slider_left"), (0,))
    out = []
    for combo in itertools.product(*values):
        blocks = combo[4:7]
        if 1 <= blocks.count("table") <= 2 and blocks.count("slider_right") <= 1 \
                and blocks.count("slider_left") <= 1:
            out.append(dict(zip(KEYS, combo)))
    return out


def _sample_condition(index: int, state: dict, n: int) -> list[list[str]]:
    rs = np.random.RandomState(index)
    names = np.array(TASK_ORDER)
    st = tuple(state[k] for k in KEYS)
    kept = []
    while len(kept) < n:
        # choice(replace=False) = permutation(34)[:5]; done on indices to stay cheap.
        idx = rs.permutation(len(TASK_ORDER))[:5]
        if check_sequence(st, idx.tolist()):
            kept.append([str(x) for x in names[idx]])
    return kept


def generate(num_sequences: int = NUM_SEQUENCES) -> list[tuple[dict, list[str]]]:
    """All (condition, 5 subtasks) pairs in official order, computed from scratch (upstream
    ``get_sequences(num_sequences)``; other counts are NOT a prefix of the 1000)."""
    conds = initial_conditions()
    base, extra = divmod(num_sequences, len(conds))
    pairs = []
    for i, cond in enumerate(conds):
        for seq in _sample_condition(i, cond, base + (1 if i < extra else 0)):
            pairs.append((cond, seq))
    np.random.RandomState(0).shuffle(pairs)  # same draws as the legacy global shuffle after seed(0)
    return pairs


def sequences_text(pairs) -> str:
    return "\n".join(json.dumps([dict(c), list(s)]) for c, s in pairs)


def fnv1_32(text: str) -> int:
    """FNV-1 32-bit over UTF-16-LE bytes with offset basis 0, as pyhash.fnv1_32() (spec Appendix B)."""
    h = 0
    for b in text.encode("utf-16-le"):
        h = (h * 16777619) & 0xFFFFFFFF
        h ^= b
    return h


def condition_seed(condition: dict) -> int:
    values = [condition[k] for k in KEYS]
    for v in values:
        if type(v) not in (int, str):
            raise VlaBenchError(f"initial condition values must be plain int/str, got {v!r} ({type(v).__name__})")
    return fnv1_32(str({k: condition[k] for k in KEYS}.values()))


def check_condition(condition) -> dict:
    """Validate an initial-condition dict (8 keys, allowed values); return it in official key order."""
    if not isinstance(condition, dict) or set(condition) != set(KEYS):
        raise VlaBenchError(f"CALVIN initial condition must be a dict with keys {list(KEYS)}, got {condition!r}")
    allowed = {"led": (0, 1), "lightbulb": (0, 1), "slider": ("right", "left"), "drawer": ("closed", "open"),
               "grasped": (0,)}
    for k in KEYS:
        ok = allowed.get(k, ("table", "slider_right", "slider_left"))
        if condition[k] not in ok or type(condition[k]) is bool:
            raise VlaBenchError(f"CALVIN initial condition {k}={condition[k]!r} is not one of {ok}")
    return {k: (int(condition[k]) if k in ("led", "lightbulb", "grasped") else condition[k]) for k in KEYS}


def condition_to_obs(condition: dict) -> tuple[np.ndarray, np.ndarray]:
    """(robot_obs (15), scene_obs (24)) for an initial condition, FNV-1 seeded as upstream (spec §6.7)."""
    cond = check_condition(condition)
    rs = np.random.RandomState(condition_seed(cond))
    spots = [TABLE_SPOTS[0], TABLE_SPOTS[1]]
    rs.shuffle(spots)
    scene = np.zeros(24)
    scene[0] = 0.28 if cond["slider"] == "left" else 0.0
    scene[1] = 0.22 if cond["drawer"] == "open" else 0.0
    scene[3] = 0.088 if cond["lightbulb"] == 1 else 0.0
    scene[4] = cond["lightbulb"]
    scene[5] = cond["led"]

    def spot(value, table_pos):
        return {"slider_right": SLIDER_RIGHT_POS, "slider_left": SLIDER_LEFT_POS}.get(value, table_pos)

    scene[6:9] = spot(cond["red_block"], spots[0])
    scene[11] = rs.uniform(*YAW_RANGE)
    scene[12:15] = spot(cond["blue_block"], spots[1] if cond["red_block"] == "table" else spots[0])
    scene[17] = rs.uniform(*YAW_RANGE)
    scene[18:21] = spot(cond["pink_block"], spots[1])
    scene[23] = rs.uniform(*YAW_RANGE)
    return np.array(ROBOT_OBS, dtype=np.float64), scene


def scene_obs_matrix_sha256(pairs) -> str:
    mat = np.stack([condition_to_obs(c)[1] for c, _ in pairs]).astype("<f8")
    return hashlib.sha256(mat.tobytes()).hexdigest()


def cache_path(num_sequences: int = NUM_SEQUENCES) -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vla-bench" / "calvin" / f"{VERSION}-n{num_sequences}.json"


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@lru_cache(maxsize=4)
def official_sequences(num_sequences: int = NUM_SEQUENCES) -> tuple[tuple[dict, tuple[str, ...]], ...]:
    """The official pairs; loaded from the hash-verified user cache, else generated and cached.

    For 1000 the text must hash to the spec's SHA-256; other counts are checked against the hash stored
    with the cache file (upstream publishes none)."""
    expected = SEQUENCES_SHA256 if num_sequences == NUM_SEQUENCES else None
    path = cache_path(num_sequences)
    text = None
    if path.exists():
        try:
            data = json.loads(path.read_text())
            cand = "\n".join(data["lines"])
            if data.get("version") == VERSION and _sha(cand) == (expected or data["sha256"]):
                text = cand
        except (OSError, ValueError, KeyError, TypeError):
            text = None
    if text is None:
        text = sequences_text(generate(num_sequences))
        if expected and _sha(text) != expected:
            raise VlaBenchError("CALVIN sequence generation did not reproduce the official SHA-256 "
                                "(NumPy's legacy RNG changed?); refusing to evaluate on different sequences")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            from vla_bench.fileio import atomic_write

            atomic_write(path, json.dumps({"version": VERSION, "num_sequences": num_sequences,
                                           "sha256": _sha(text), "lines": text.split("\n")}))
        except (OSError, VlaBenchError):
            pass  # read-only home: regenerate next time
    out = []
    for line in text.split("\n"):
        cond, seq = json.loads(line)
        out.append((cond, tuple(seq)))
    return tuple(out)
