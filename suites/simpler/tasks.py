"""The four SimplerEnv-WidowX (Bridge) tasks as data: env ids, instructions, step limits, layouts.

Read from ManiSkill 3.0.1 (`mani_skill/envs/tasks/digital_twins/bridge_dataset_eval/`); no simulator import.
"""
from __future__ import annotations

from dataclasses import dataclass

SPLIT = "widowx_bridge"
CAMERA = "3rd_view_camera"
CONTROL_MODE = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
OFFICIAL_EPISODES = 24  # SimplerEnv's --obj-episode-range 0 24; the MS3 script evaluates ids 0..23 with seed = id


@dataclass(frozen=True)
class BridgeTask:
    env_id: str
    short: str  # the column name of the paper's SimplerEnv table
    instruction: str
    max_steps: int
    scene: str  # "flat_table" or "sink"
    source: str  # model ids of the source and target objects
    target: str
    positions: int  # P object-position configurations
    orientations: int  # Q orientation configurations; episode e -> ((e mod P*Q) // Q, e mod Q)

    @property
    def layouts(self) -> int:
        return self.positions * self.orientations


TASKS: dict[str, BridgeTask] = {
    t.env_id: t
    for t in (
        BridgeTask("PutSpoonOnTableClothInScene-v1", "Put Spoon", "put the spoon on the towel", 60, "flat_table",
                   "bridge_spoon_generated_modified", "table_cloth_generated_shorter", 12, 2),
        BridgeTask("PutCarrotOnPlateInScene-v1", "Put Carrot", "put carrot on plate", 60, "flat_table",
                   "bridge_carrot_generated_modified", "bridge_plate_objaverse_larger", 12, 2),
        BridgeTask("StackGreenCubeOnYellowCubeBakedTexInScene-v1", "Stack Block",
                   "stack the green block on the yellow block", 60, "flat_table",
                   "baked_green_cube_3cm", "baked_yellow_cube_3cm", 24, 1),
        BridgeTask("PutEggplantInBasketScene-v1", "Put Eggplant", "put eggplant into yellow basket", 120, "sink",
                   "eggplant", "dummy_sink_target_plane", 8, 8),
    )
}
EGGPLANT = "PutEggplantInBasketScene-v1"


def layout_of(task: BridgeTask, episode_id: int) -> tuple[int, int]:
    """(position index, orientation index) ManiSkill uses for an episode id."""
    e = episode_id % task.layouts
    return e // task.orientations, e % task.orientations
