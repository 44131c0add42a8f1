"""``SimplerSuite``: the four SimplerEnv-WidowX visual-matching tasks on ManiSkill3 with their official protocol.

Listing episodes and the protocol imports neither mani_skill nor sapien; only ``make_env`` does.
"""
from __future__ import annotations

from vla_bench.suite import Column, EnvConfig, ReportLayout, Table, check_split
from vla_bench.suites.simpler import protocol as P
from vla_bench.suites.simpler.outcome import OUTCOMES
from vla_bench.suites.simpler.tasks import EGGPLANT, OFFICIAL_EPISODES, SPLIT, TASKS, layout_of
from vla_bench.types import Configurable, EpisodeSpec, EvalProtocol, VlaBenchError

# Column titles and reference-CSV keys of the UD-VLA paper's SimplerEnv table.
_COLUMNS = {"PutSpoonOnTableClothInScene-v1": ("Put Spoon", "spoon"),
            "PutCarrotOnPlateInScene-v1": ("Put Carrot", "carrot"),
            "StackGreenCubeOnYellowCubeBakedTexInScene-v1": ("Stack Block", "block"),
            "PutEggplantInBasketScene-v1": ("Put Eggplant", "eggplant")}
_TITLES = tuple(title for title, _ in _COLUMNS.values())
SIMPLER_REPORT = ReportLayout(
    tables=(
        Table("simpler", "SimplerEnv-WidowX: success rate", reference=True, notes=("Overall = mean of the four tasks.",),
              columns=(*(Column(title, task=task, reference=ref) for task, (title, ref) in _COLUMNS.items()),
                       Column("Overall", "mean", of=_TITLES, reference="overall"))),
        Table("simpler_grasp", "SimplerEnv-WidowX: grasp rate",
              notes=("Grasp rate: the gripper held the source object at some step of the episode.",),
              columns=(*(Column(title, "flag:grasped", task=task) for task, (title, _) in _COLUMNS.items()),
                       Column("Overall", "flag:grasped", ci=False))),
        Table("simpler_outcomes", "SimplerEnv-WidowX: why episodes failed, per task", kind="outcomes"),
    ),
    outcomes=OUTCOMES,
    reference_csv="simpler.csv",
    plots=("rates",), plot_reference=("UD-VLA",),
)


class SimplerSuite(Configurable):
    """SimplerEnv-WidowX.

    Options (each non-default one is recorded in the protocol's deviations):
    ``eggplant_full_layouts``: evaluate all 64 ManiSkill3 eggplant layouts instead of ids 0-23.
    ``success_mode``: "final" (official: success flag at the last step, episode runs to its step limit),
    "early_stop" (end at the first success) or "any" (success if it ever held).
    ``max_steps``: one step limit for every task instead of 60/120 (some VLA papers use 120).
    ``render_backend``: None picks "gpu" where an NVIDIA device exists, else "cpu" (SAPIEN on Mesa lavapipe);
    rendering choice only, not a protocol change.
    """

    name = "simpler"
    expert = "simpler-expert"  # what eval and record run when no --policy is named
    default_split = SPLIT
    report = SIMPLER_REPORT
    packages = P.PACKAGES

    def __init__(self, eggplant_full_layouts: bool = False, success_mode: str = "final",
                 max_steps: int | None = None, render_backend: str | None = None):
        if success_mode not in P.SUCCESS_MODES:
            raise VlaBenchError(f"simpler: unknown success_mode {success_mode!r}; "
                                f"choose one of {', '.join(P.SUCCESS_MODES)}")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise VlaBenchError(f"simpler: max_steps must be a positive integer or None, got {max_steps!r}")
        self.eggplant_full_layouts = bool(eggplant_full_layouts)
        self.success_mode = success_mode
        self.max_steps = max_steps
        self.render_backend = render_backend

    def splits(self) -> list[str]:
        return [SPLIT]

    def tasks(self, split: str | None = None) -> list[str]:
        check_split(self, split)
        return list(TASKS)

    def episodes_per_task(self, task: str) -> int:
        if task not in TASKS:
            raise VlaBenchError(f"simpler: unknown task {task!r}; tasks are: {', '.join(TASKS)}")
        if task == EGGPLANT and self.eggplant_full_layouts:
            return TASKS[task].layouts
        return OFFICIAL_EPISODES

    def step_limit(self, task: str) -> int:
        return self.max_steps or TASKS[task].max_steps

    def episodes(self, split: str | None = None) -> list[EpisodeSpec]:
        split = check_split(self, split)
        out = []
        for env_id, task in TASKS.items():
            for k in range(self.episodes_per_task(env_id)):
                pos, rot = layout_of(task, k)
                out.append(EpisodeSpec(
                    suite=self.name, split=split, episode_id=f"{env_id}/{k}", index=len(out), task=env_id,
                    subtasks=(env_id,), seed=k, instructions=(task.instruction,),
                    init_state={"episode_id": k, "position_index": pos, "orientation_index": rot},
                    max_steps=self.step_limit(env_id),
                ))
        return out

    def protocol(self, split: str | None = None) -> EvalProtocol:
        split = check_split(self, split)
        return P.make_protocol(split, self.success_mode, {k: self.step_limit(k) for k in TASKS},
                               {k: self.episodes_per_task(k) for k in TASKS},
                               P.deviations(self.eggplant_full_layouts, self.success_mode, self.max_steps))

    def make_env(self, config: EnvConfig | None = None):
        from vla_bench.suites.simpler.env import SimplerEpisodeEnv

        return SimplerEpisodeEnv(self, config or EnvConfig())
