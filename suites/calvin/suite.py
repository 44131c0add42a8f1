"""``CalvinSuite``: the CALVIN long-horizon benchmark (1000 chains of 5 subtasks on scene D).

Splits ABCD_D, ABC_D and D_D name the training data; all are evaluated on scene D with the same official
sequences. Listing episodes and the protocol reads only YAML/JSON (no simulator import).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

from vla_bench.suite import EnvConfig, check_split
from vla_bench.suites.calvin import assets, sequences
from vla_bench.types import EpisodeSpec, EvalProtocol, VlaBenchError

SPLITS = {"ABC_D": "A,B,C", "ABCD_D": "A,B,C,D", "D_D": "D"}  # split -> training environments
PROTOCOL_VERSION = "calvin-eval-1 (calvin@fa03f01, calvin_env@797142c semantics)"
RENDERERS = ("tiny", "egl")


@lru_cache(maxsize=2)
def validation_instructions(root: str) -> dict[str, str]:
    """task -> instruction (entry 0 of ``annotations/new_playtable_validation.yaml``)."""
    data = yaml.safe_load((Path(root) / "annotations" / "new_playtable_validation.yaml").read_text())
    return {task: strings[0] for task, strings in data.items()}


class CalvinSuite:
    name = "calvin"
    default_split = "ABC_D"

    def __init__(self, num_sequences: int = sequences.NUM_SEQUENCES, scene: str = "D",
                 action_mode: str = "relative", renderer: str = "tiny"):
        if isinstance(num_sequences, bool) or not isinstance(num_sequences, int) or not 1 <= num_sequences <= 10000:
            raise VlaBenchError(f"CALVIN num_sequences must be an integer in 1..10000, got {num_sequences!r}")
        if scene not in ("A", "B", "C", "D"):
            raise VlaBenchError(f"unknown CALVIN scene {scene!r}; choose one of A, B, C, D (official: D)")
        if action_mode not in ("relative", "absolute"):
            raise VlaBenchError(f"unknown CALVIN action_mode {action_mode!r}; choose relative or absolute")
        if renderer not in RENDERERS:
            raise VlaBenchError(f"unknown CALVIN renderer {renderer!r}; choose one of {', '.join(RENDERERS)}")
        self.num_sequences, self.scene = num_sequences, scene
        self.action_mode, self.renderer = action_mode, renderer

    def options(self) -> dict[str, Any]:
        return {"num_sequences": self.num_sequences, "scene": self.scene, "action_mode": self.action_mode,
                "renderer": self.renderer}

    def splits(self) -> list[str]:
        return list(SPLITS)

    def tasks(self, split: str | None = None) -> list[str]:
        check_split(self, split)
        return list(sequences.TASK_ORDER)

    def episodes(self, split: str | None = None) -> list[EpisodeSpec]:
        split = check_split(self, split)
        instr = validation_instructions(str(assets.calvin_root()))
        out = []
        for i, (cond, chain) in enumerate(sequences.official_sequences(self.num_sequences)):
            robot_obs, scene_obs = sequences.condition_to_obs(cond)
            out.append(EpisodeSpec(
                suite=self.name, split=split, episode_id=f"seq{i:04d}", index=i, task=chain[0],
                subtasks=tuple(chain), seed=sequences.condition_seed(cond),
                instructions=tuple(instr[t] for t in chain),
                init_state={"condition": dict(cond), "robot_obs": robot_obs.tolist(),
                            "scene_obs": scene_obs.tolist()},
                max_steps=360,
            ))
        return out

    def deviations(self) -> tuple[str, ...]:
        dev = []
        if self.num_sequences != sequences.NUM_SEQUENCES:
            dev.append(f"num_sequences={self.num_sequences} (official 1000)")
        if self.scene != "D":
            dev.append(f"eval_scene={self.scene} (official D)")
        if self.action_mode != "relative":
            dev.append(f"action_mode={self.action_mode} (official relative)")
        if self.renderer == "tiny":
            dev.append("renderer=tiny: TinyRenderer images (official datasets/evaluation render with EGL; "
                       "not pixel-identical; physics unaffected)")
        return tuple(dev)

    def protocol(self, split: str | None = None) -> EvalProtocol:
        split = check_split(self, split)
        constants = {
            "ep_len": 360, "chain_length": 5, "num_sequences": self.num_sequences,
            "eval_scene": self.scene, "train_scenes": SPLITS[split],
            "cameras": {"rgb_static": [200, 200], "rgb_gripper": [84, 84]},
            "control_hz": 30, "physics_hz": 240, "substeps": 8,
            "action_mode": self.action_mode, "action_scale": {"pos_m": 0.02, "orn_rad": 0.05},
            "gripper_binarisation": "+1 if a[6] > 0 else -1",
            "reset_policy_each_subtask": True, "reset_between_subtasks": False,
            "renderer": self.renderer, "robot": "panda_longer_finger",
            "sequence_generator": sequences.VERSION,
            "sequences_sha256": sequences.SEQUENCES_SHA256 if self.num_sequences == 1000 else None,
            "button_reset_semantics": "calvin_env 797142c (button logical state := LED state)",
        }
        return EvalProtocol(suite=self.name, split=split, version=PROTOCOL_VERSION, constants=constants,
                            deviations=self.deviations(), asset_checksums=assets.checksums())

    def make_env(self, config: EnvConfig = EnvConfig()):
        from vla_bench.suites.calvin.env import CalvinEpisodeEnv  # imports PyBullet

        return CalvinEpisodeEnv(config, scene=self.scene, action_mode=self.action_mode, renderer=self.renderer)
