"""The official CALVIN evaluation protocol as data (calvin@fa03f01 ``evaluate_policy.py``, calvin_env@797142c
semantics): step limit, chain length, action spaces, rates. Imports no simulator."""
from __future__ import annotations

from typing import Any

import numpy as np

from vla_bench.types import ActionSpec, EvalProtocol

VERSION = "calvin-eval-1 (calvin@fa03f01, calvin_env@797142c semantics)"
SPLITS = {"ABC_D": "A,B,C", "ABCD_D": "A,B,C,D", "D_D": "D"}  # split -> training environments
SPLIT_TITLES = {"ABCD_D": "ABCD→D", "ABC_D": "ABC→D", "D_D": "D→D"}
DEFAULT_SPLIT = "ABC_D"
EP_LEN = 360            # steps per subtask (upstream EP_LEN)
CHAIN_LENGTH = 5        # subtasks per sequence
NUM_SEQUENCES = 1000
EVAL_SCENE = "D"
CONTROL_HZ = 30
PHYSICS_HZ = 240
RENDERERS = ("tiny", "egl")
PACKAGES = ("pybullet",)

NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
GRIPPER = "+1 open, -1 close (any float is binarised: +1 if a[6] > 0 else -1, as upstream's policy wrapper)"
RELATIVE_SPEC = ActionSpec(
    dim=7, low=(-1.0,) * 7, high=(1.0,) * 7, mode="relative", names=NAMES, gripper_index=6,
    gripper_convention=GRIPPER, binary_gripper=True,
    frame="world-frame TCP deltas: 0.02 m and 0.05 rad (PyBullet Euler) per unit, added to a target pose "
          "that is set at reset and never re-synced; the env does not clip (as upstream)",
)
ABSOLUTE_SPEC = ActionSpec(
    dim=7, low=(-1.0, -1.0, 0.0, -np.pi, -np.pi, -np.pi, -1.0), high=(1.0, 1.0, 1.5, np.pi, np.pi, np.pi, 1.0),
    mode="absolute", names=NAMES, gripper_index=6, gripper_convention=GRIPPER, binary_gripper=True,
    frame="world-frame TCP pose: position (m) and PyBullet Euler (rad); IK to joint targets, no clipping",
)


def deviations(num_sequences: int, scene: str, action_mode: str, renderer: str,
               fresh_physics: bool = True, chain_length: int = CHAIN_LENGTH) -> tuple[str, ...]:
    dev = []
    if num_sequences != NUM_SEQUENCES:
        dev.append(f"num_sequences={num_sequences} (official 1000)")
    if scene != EVAL_SCENE:
        dev.append(f"eval_scene={scene} (official D)")
    if action_mode != "relative":
        dev.append(f"action_mode={action_mode} (official relative)")
    if renderer == "tiny":
        dev.append("renderer=tiny: TinyRenderer images (official datasets/evaluation render with EGL; "
                   "not pixel-identical; physics unaffected)")
    if not fresh_physics:
        dev.append("fresh_physics=False: the PyBullet world is reused across episodes, so an episode's "
                   "physics can depend on the episodes its worker ran before")
    if chain_length != CHAIN_LENGTH:
        dev.append(f"chain_length={chain_length}: each sequence is cut to its first {chain_length} subtask(s) "
                   f"(official {CHAIN_LENGTH}); Avg. Len. is out of {chain_length}, not comparable to published rows")
    return tuple(dev)


def make_protocol(split: str, opts: dict[str, Any], tasks: list[str], sequence_version: str,
                  sequences_sha256: str | None, checksums: dict[str, str]) -> EvalProtocol:
    constants = {
        "ep_len": EP_LEN, "chain_length": opts.get("chain_length", CHAIN_LENGTH),
        "num_sequences": opts["num_sequences"],
        "eval_scene": opts["scene"], "train_scenes": SPLITS[split],
        "cameras": {"rgb_static": [200, 200], "rgb_gripper": [84, 84]},
        "physics_hz": PHYSICS_HZ, "substeps": PHYSICS_HZ // CONTROL_HZ,
        "action_mode": opts["action_mode"], "action_scale": {"pos_m": 0.02, "orn_rad": 0.05},
        "gripper_binarisation": "+1 if a[6] > 0 else -1",
        "reset_between_subtasks": False,
        "renderer": opts["renderer"], "robot": "panda_longer_finger",
        "sequence_generator": sequence_version,
        "sequences_sha256": sequences_sha256 if opts["num_sequences"] == NUM_SEQUENCES else None,
        "button_reset_semantics": "calvin_env 797142c (button logical state := LED state)",
        "fresh_physics": opts.get("fresh_physics", True),
    }
    return EvalProtocol(
        suite="calvin", split=split, version=VERSION, control_hz=CONTROL_HZ, reset_policy_each_subtask=True,
        max_steps={t: EP_LEN for t in tasks}, constants=constants,
        deviations=deviations(opts["num_sequences"], opts["scene"], opts["action_mode"], opts["renderer"],
                              opts.get("fresh_physics", True), opts.get("chain_length", CHAIN_LENGTH)),
        asset_checksums=checksums,
    )
