"""SimplerEnv-WidowX (Bridge) on ManiSkill3: the four visual-matching tasks with their official protocol.

Listing episodes and the protocol imports neither mani_skill nor sapien; only `make_env` does.
"""
from __future__ import annotations

from typing import Any

from vla_bench.suite import EnvConfig, check_split
from vla_bench.types import EpisodeSpec, EvalProtocol, VlaBenchError

from vla_bench.suites.simpler.tasks import CAMERA, CONTROL_MODE, EGGPLANT, OFFICIAL_EPISODES, SPLIT, TASKS, layout_of

SUCCESS_MODES = ("final", "early_stop", "any")
VERSION = "simpler-ms3-3.0.1/1"


class SimplerSuite:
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
    default_split = SPLIT

    def __init__(self, eggplant_full_layouts: bool = False, success_mode: str = "final",
                 max_steps: int | None = None, render_backend: str | None = None):
        if success_mode not in SUCCESS_MODES:
            raise VlaBenchError(f"simpler: unknown success_mode {success_mode!r}; "
                                f"choose one of {', '.join(SUCCESS_MODES)}")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise VlaBenchError(f"simpler: max_steps must be a positive integer or None, got {max_steps!r}")
        self.eggplant_full_layouts = bool(eggplant_full_layouts)
        self.success_mode = success_mode
        self.max_steps = max_steps
        self.render_backend = render_backend

    def options(self) -> dict[str, Any]:
        return {"eggplant_full_layouts": self.eggplant_full_layouts, "success_mode": self.success_mode,
                "max_steps": self.max_steps, "render_backend": self.render_backend}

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
        deviations = []
        if self.eggplant_full_layouts:
            deviations.append("eggplant_full_layouts: PutEggplantInBasketScene-v1 over all 64 ManiSkill3 layouts "
                              "(official: episode ids 0-23)")
        if self.success_mode != "final":
            deviations.append(f"success_mode={self.success_mode} (official: success at the final step, no early stop)")
        if self.max_steps is not None:
            deviations.append(f"max_steps={self.max_steps} for every task (official: 60, eggplant 120)")
        checksums: dict[str, str] = {}
        try:
            from vla_bench.suites.simpler.assets import key_checksums, maniskill_dir, standin_files

            folder = maniskill_dir()
            checksums = key_checksums(folder)
            standins = standin_files(folder)
            if standins:
                deviations.append("stand-in assets (not the upstream files; not official SimplerEnv numbers): "
                                  + ", ".join(s.rsplit("bridge_v2_real2sim_dataset/", 1)[-1] for s in standins))
        except VlaBenchError:
            deviations.append("assets not found when the protocol was built (stand-ins could not be checked)")
        constants = {
            "tasks": list(TASKS),
            "instructions": {k: t.instruction for k, t in TASKS.items()},
            "max_steps": {k: self.step_limit(k) for k in TASKS},
            "episodes_per_task": {k: self.episodes_per_task(k) for k in TASKS},
            "episode_ids": "0..n-1 per task; ManiSkill layout = ((id mod P*Q) // Q, id mod Q)",
            "seed": "seed = episode id (SimplerEnv maniskill3 script with --seed 0, one env)",
            "control_hz": 5, "sim_hz": 500, "sim_backend": "physx_cpu", "num_envs": 1,
            "control_mode": CONTROL_MODE, "obs_mode": "rgb+segmentation",
            "camera": CAMERA, "image_size": [480, 640], "rgb_overlay_mode": "background",
            "success": {"final": "env success flag at the last step; the episode runs to its step limit",
                        "early_stop": "first step with the success flag ends the episode",
                        "any": "success flag held at any step; runs to the step limit"}[self.success_mode],
            "success_mode": self.success_mode,
            "partial_metrics": ["grasped = ManiSkill is_src_obj_grasped (any step)",
                                "consecutive_grasp (>=5 steps, any time)", "src_on_target_final (final step)"],
            "reset_policy_each_subtask": False,
            "reference": "ManiSkill3 -v1 envs (SimplerEnv maniskill3 branch); published SimplerEnv numbers "
                         "come from the ManiSkill2 -v0 envs (eggplant layouts differ)",
        }
        return EvalProtocol(suite=self.name, split=split, version=VERSION, constants=constants,
                            deviations=tuple(deviations), asset_checksums=checksums)

    def make_env(self, config: EnvConfig | None = None):
        from vla_bench.suites.simpler.env import SimplerEpisodeEnv

        return SimplerEpisodeEnv(self, config or EnvConfig())
