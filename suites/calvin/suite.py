"""``CalvinSuite``: the CALVIN long-horizon benchmark (1000 chains of 5 subtasks on scene D).

Splits ABCD_D, ABC_D and D_D name the training data; all are evaluated on scene D with the same official
sequences. Listing episodes and the protocol reads only YAML/JSON (no simulator import).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import yaml

from vla_bench.suite import Column, EnvConfig, ReportLayout, Table, check_split
from vla_bench.suites.calvin import assets, sequences
from vla_bench.suites.calvin import protocol as P
from vla_bench.suites.calvin.outcome import OUTCOMES
from vla_bench.types import Configurable, EpisodeSpec, EvalProtocol, VlaBenchError

CALVIN_REPORT = ReportLayout(
    tables=(
        Table("calvin", "CALVIN: tasks completed in a row", split_column="Task", reference=True, columns=(
            *(Column(str(i), f"chain:{i}", pct=False, reference=f"task{i}") for i in range(1, P.CHAIN_LENGTH + 1)),
            Column("Avg. Len.", "avg_len", reference="avg_len"),
            Column("N", "n"),
        )),
        Table("calvin_per_subtask", "CALVIN: success per subtask", kind="per_subtask", split_column="Task"),
        Table("calvin_outcomes", "CALVIN: why chains failed, per failed subtask", kind="outcomes",
              split_column="Task", group="failed_subtask", group_title="Failed subtask"),
    ),
    outcomes=OUTCOMES,
    split_titles=P.SPLIT_TITLES, reference_csv="calvin.csv", reference_split="split", chain_length=P.CHAIN_LENGTH,
    plots=("rates", "chain_length", "breakdown"), plot_reference=("UD-VLA",),
)


@lru_cache(maxsize=2)
def validation_instructions(root: str) -> dict[str, str]:
    """task -> instruction (entry 0 of ``annotations/new_playtable_validation.yaml``)."""
    data = yaml.safe_load((Path(root) / "annotations" / "new_playtable_validation.yaml").read_text())
    return {task: strings[0] for task, strings in data.items()}


class CalvinSuite(Configurable):
    """CALVIN under its official protocol. Options (any non-default one is a listed deviation):
    ``num_sequences`` (official 1000), ``scene`` (official D), ``action_mode`` (official relative),
    ``renderer`` ("tiny" or "egl"), ``fresh_physics`` (official True: a fresh PyBullet world per episode, so
    no episode depends on what its worker ran before), ``chain_length`` (official 5: every sequence is cut to its
    first k subtasks; recording or evaluating single subtasks, e.g. a small trained model's first subtask)."""

    name = "calvin"
    expert = "calvin-expert"  # what eval and record run when no --policy is named
    default_split = P.DEFAULT_SPLIT
    report = CALVIN_REPORT
    packages = P.PACKAGES

    def __init__(self, num_sequences: int = sequences.NUM_SEQUENCES, scene: str = "D",
                 action_mode: str = "relative", renderer: str = "tiny", fresh_physics: bool = True,
                 chain_length: int = P.CHAIN_LENGTH):
        if isinstance(num_sequences, bool) or not isinstance(num_sequences, int) or not 1 <= num_sequences <= 10000:
            raise VlaBenchError(f"CALVIN num_sequences must be an integer in 1..10000, got {num_sequences!r}")
        if scene not in ("A", "B", "C", "D"):
            raise VlaBenchError(f"unknown CALVIN scene {scene!r}; choose one of A, B, C, D (official: D)")
        if action_mode not in ("relative", "absolute"):
            raise VlaBenchError(f"unknown CALVIN action_mode {action_mode!r}; choose relative or absolute")
        if renderer not in P.RENDERERS:
            raise VlaBenchError(f"unknown CALVIN renderer {renderer!r}; choose one of {', '.join(P.RENDERERS)}")
        if not isinstance(fresh_physics, bool):
            raise VlaBenchError(f"CALVIN fresh_physics must be true or false, got {fresh_physics!r}")
        if isinstance(chain_length, bool) or not isinstance(chain_length, int) or not 1 <= chain_length <= P.CHAIN_LENGTH:
            raise VlaBenchError(f"CALVIN chain_length must be an integer in 1..{P.CHAIN_LENGTH}, got {chain_length!r}")
        self.chain_length = chain_length
        self.num_sequences, self.scene = num_sequences, scene
        self.action_mode, self.renderer, self.fresh_physics = action_mode, renderer, fresh_physics

    def splits(self) -> list[str]:
        return list(P.SPLITS)

    def tasks(self, split: str | None = None) -> list[str]:
        check_split(self, split)
        return list(sequences.TASK_ORDER)

    def episodes(self, split: str | None = None) -> list[EpisodeSpec]:
        split = check_split(self, split)
        instr = validation_instructions(str(assets.calvin_root()))
        out = []
        for i, (cond, chain) in enumerate(sequences.official_sequences(self.num_sequences)):
            robot_obs, scene_obs = sequences.condition_to_obs(cond)
            chain = tuple(chain)[:self.chain_length]
            out.append(EpisodeSpec(
                suite=self.name, split=split, episode_id=f"seq{i:04d}", index=i, task=chain[0],
                subtasks=tuple(chain), seed=sequences.condition_seed(cond),
                instructions=tuple(instr[t] for t in chain),
                init_state={"condition": dict(cond), "robot_obs": robot_obs.tolist(),
                            "scene_obs": scene_obs.tolist()},
                max_steps=P.EP_LEN,
            ))
        return out

    def deviations(self) -> tuple[str, ...]:
        return P.deviations(self.num_sequences, self.scene, self.action_mode, self.renderer, self.fresh_physics,
                            self.chain_length)

    def protocol(self, split: str | None = None) -> EvalProtocol:
        split = check_split(self, split)
        sha = sequences.SEQUENCES_SHA256 if self.num_sequences == sequences.NUM_SEQUENCES else None
        return P.make_protocol(split, self.options(), list(sequences.TASK_ORDER), sequences.VERSION, sha,
                               assets.protocol_checksums())

    def make_env(self, config: EnvConfig = EnvConfig()):
        from vla_bench.suites.calvin.env import CalvinEpisodeEnv  # imports PyBullet

        return CalvinEpisodeEnv(config, scene=self.scene, action_mode=self.action_mode, renderer=self.renderer,
                                fresh_physics=self.fresh_physics)
