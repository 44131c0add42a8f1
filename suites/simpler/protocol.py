"""The SimplerEnv-WidowX (Bridge, ManiSkill3) evaluation protocol as data: action space, step limits, success
modes, deviations. Imports neither mani_skill nor sapien."""
from __future__ import annotations

import numpy as np

from vla_bench.types import ActionSpec, EvalProtocol
from vla_bench.suites.simpler.tasks import CAMERA, CONTROL_MODE, TASKS

VERSION = "simpler-ms3-3.0.1/1"
SUCCESS_MODES = ("final", "early_stop", "any")
CONTROL_HZ = 5
SIM_HZ = 500
PACKAGES = ("mani-skill", "sapien", "torch")

ACTION_SPEC = ActionSpec(
    dim=7,
    # ManiSkill's Box: the +-1 position bound is a placeholder (not clipped); policies emit a few cm per step.
    low=(-1.0, -1.0, -1.0, -np.pi / 2, -np.pi / 2, -np.pi / 2, -1.0),
    high=(1.0, 1.0, 1.0, np.pi / 2, np.pi / 2, np.pi / 2, 1.0),
    mode="relative",
    names=("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
    gripper_index=6,
    gripper_convention="+1 open, -1 close (clipped to [-1, 1], linear to a finger target of 0.014..0.038 m)",
    binary_gripper=False,
    frame="robot base frame, metres/radians; added to the controller's target EE pose; rotation read as XYZ Euler "
          "angles and left-multiplied (base-aligned) onto the target orientation",
)
STANDIN_WARNING = ("SimplerEnv numbers above were produced with stand-in asset files (see assets README): "
                   "they are not official SimplerEnv numbers.")


def deviations(eggplant_full_layouts: bool, success_mode: str, max_steps: int | None) -> list[str]:
    out = []
    if eggplant_full_layouts:
        out.append("eggplant_full_layouts: PutEggplantInBasketScene-v1 over all 64 ManiSkill3 layouts "
                   "(official: episode ids 0-23)")
    if success_mode != "final":
        out.append(f"success_mode={success_mode} (official: success at the final step, no early stop)")
    if max_steps is not None:
        out.append(f"max_steps={max_steps} for every task (official: 60, eggplant 120)")
    return out


def asset_state() -> tuple[dict[str, str], list[str], list[str]]:
    """(checksums of the key files, deviations, warnings) for the assets that resolve here."""
    from vla_bench.suites.simpler.assets import maniskill_dir, protocol_checksums, standin_files
    from vla_bench.types import VlaBenchError

    try:
        folder = maniskill_dir()
    except VlaBenchError:
        return {}, ["assets not found when the protocol was built (stand-ins could not be checked)"], []
    standins = standin_files(folder)
    if not standins:
        return protocol_checksums(folder), [], []
    dev = ("stand-in assets (not the upstream files; not official SimplerEnv numbers): "
           + ", ".join(s.rsplit("bridge_v2_real2sim_dataset/", 1)[-1] for s in standins))
    return protocol_checksums(folder), [dev], [STANDIN_WARNING]


def make_protocol(split: str, success_mode: str, step_limits: dict[str, int], episodes_per_task: dict[str, int],
                  deviations_: list[str]) -> EvalProtocol:
    checksums, asset_devs, warnings = asset_state()
    constants = {
        "tasks": list(TASKS),
        "instructions": {k: t.instruction for k, t in TASKS.items()},
        "episodes_per_task": episodes_per_task,
        "episode_ids": "0..n-1 per task; ManiSkill layout = ((id mod P*Q) // Q, id mod Q)",
        "seed": "seed = episode id (SimplerEnv maniskill3 script with --seed 0, one env)",
        "sim_hz": SIM_HZ, "sim_backend": "physx_cpu", "num_envs": 1,
        "control_mode": CONTROL_MODE, "obs_mode": "rgb+segmentation",
        "camera": CAMERA, "image_size": [480, 640], "rgb_overlay_mode": "background",
        "success": {"final": "env success flag at the last step; the episode runs to its step limit",
                    "early_stop": "first step with the success flag ends the episode",
                    "any": "success flag held at any step; runs to the step limit"}[success_mode],
        "success_mode": success_mode,
        "partial_metrics": ["grasped = ManiSkill is_src_obj_grasped (any step)",
                            "consecutive_grasp (>=5 steps, any time)", "src_on_target_final (final step)"],
        "reference": "ManiSkill3 -v1 envs (SimplerEnv maniskill3 branch); published SimplerEnv numbers "
                     "come from the ManiSkill2 -v0 envs (eggplant layouts differ)",
    }
    return EvalProtocol(suite="simpler", split=split, version=VERSION, control_hz=CONTROL_HZ,
                        reset_policy_each_subtask=False, max_steps=dict(step_limits), constants=constants,
                        deviations=tuple(deviations_ + asset_devs), warnings=tuple(warnings),
                        asset_checksums=checksums)
