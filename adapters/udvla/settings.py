"""Per-suite settings of the released UD-VLA evaluation (OpenHelix-Team/Unified-Diffusion-VLA, HEAD 97756cc).

One ``SuiteSettings`` per suite; ``SOURCES`` says where each value was read (docs/udvla.md prints the same
table). Paths are relative to the release repository; ``RoboVLMs/`` is ``reference/RoboVLMs/``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from vla_bench.types import VlaBenchError


@dataclass(frozen=True)
class SuiteSettings:
    suite: str
    image_keys: tuple[str, ...]             # harness camera names, in layout view order
    views: tuple[tuple[str, int, int], ...]  # (name, grid_h, grid_w)
    rotate180: bool
    normalizer: str                          # ActionNormalizer preset
    fast_tokenizer: str                      # the release's FAST folder for this suite's checkpoint
    chunk: int                               # FAST time horizon T (env steps per call)
    action_len: int                          # action window: BOA + slots
    steps: int                               # JD3P denoising steps
    id_image_steps: int                      # two-stage ("ID") decoder: image phase
    id_action_steps: int                     # two-stage decoder: action phase (tau carried over)
    header_chars: str                        # header characters allowed at image positions
    gripper_threshold: float                 # unnormalised gripper > threshold -> +1 (open), else -1
    rotation: str | None = None              # "rpy->axangle": SimplerEnv's rotation conversion
    checkpoint: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


CALVIN = SuiteSettings(
    suite="calvin", image_keys=("rgb_static", "rgb_gripper"), views=(("static", 25, 25), ("gripper", 10, 10)),
    rotate180=False, normalizer="calvin", fast_tokenizer="fast_calvin_abcd_a10_s50", chunk=10, action_len=70,
    steps=72, id_image_steps=64, id_action_steps=28, header_chars="1*025", gripper_threshold=0.0,
    checkpoint="chenpyyy/UD-VLA_CALVIN_ABCD_D (released)")

LIBERO = SuiteSettings(
    suite="libero", image_keys=("agentview", "wrist"), views=(("static", 25, 25), ("gripper", 10, 10)),
    rotate180=True, normalizer="libero", fast_tokenizer="fast_libero_all_t10_s50", chunk=10, action_len=70,
    steps=72, id_image_steps=64, id_action_steps=24, header_chars="*012345", gripper_threshold=0.0,
    checkpoint="UNIVLA_LIBERO_VIDEO_BS64_32k_mi_w80_1004 (not released)",
    notes=("run_all.sh evaluates another checkpoint (UNIVLA_LIBERO_VIDEO_BS48_24k_mi_0912/checkpoint-48000) with "
           "96 steps: use the preset 'libero-96' for it",))

SIMPLER = SuiteSettings(
    suite="simpler", image_keys=("3rd_view_camera",), views=(("static", 25, 25),), rotate180=False,
    normalizer="bridge", fast_tokenizer="fast_bridge_trainval_t10_s50", chunk=10, action_len=72, steps=128,
    id_image_steps=64, id_action_steps=28, header_chars="*0123456", gripper_threshold=0.5,
    rotation="rpy->axangle", checkpoint="UNIVLA_SIMPLERENV_BRIDGE_VIDEO_BS256_60k_a10 (not released)",
    notes=("the release has no two-stage decoder for SimplerEnv: ID uses CALVIN's 64+28",
           "the paper trains Bridge with chunk 5; preset 'simpler-t5' is the release's t5 checkpoint"))

PRESETS: dict[str, SuiteSettings] = {
    "calvin": CALVIN,
    "libero": LIBERO,
    "libero-96": replace(LIBERO, steps=96, checkpoint="UNIVLA_LIBERO_VIDEO_BS48_24k_mi_0912/checkpoint-48000",
                         notes=()),
    "simpler": SIMPLER,
    # bridge_univla_dis.bash: t5 tokenizer, 96 steps. Its wrapper ignores --predict_action_frames and decodes
    # with T=10 (a 5-step tokenizer's 35 coefficients zero-padded to 70); here T=5, the chunk it was trained on.
    "simpler-t5": replace(SIMPLER, fast_tokenizer="fast_bridge_t5_s50", chunk=5, steps=96,
                          checkpoint="UNIVLA_SIMPLERENV_BRIDGE_VIDEO_BS192_72k (not released)",
                          notes=("the released wrapper decodes this checkpoint's chunks with T=10; T=5 here",)),
}

_R = "RoboVLMs/scripts"
_E = "RoboVLMs/eval"
# field -> {preset: source}
SOURCES: dict[str, dict[str, str]] = {
    "steps": {
        "calvin": f"`{_R}/calvin/run_eval_calvin_univla_i2ia_dis.sh`: `--steps 72` (checkpoint chenpyyy/UD-VLA_CALVIN_ABCD_D)",
        "libero": f"`{_R}/libero/run_eval_libero_univla_dis_libero_{{spatial,object,goal,10}}_mutilgpu.sh`: `steps=72`",
        "libero-96": f"`{_R}/libero/run_all.sh`: `steps=96`",
        "simpler": f"`{_R}/bridege/bridge_univla_dis_a10.bash`: `steps=128`",
        "simpler-t5": f"`{_R}/bridege/bridge_univla_dis.bash`: `--steps 96`",
    },
    "id_steps": {
        "calvin": f"`{_E}/calvin/evaluate_ddp-emu.py`: `--image_steps 64 --action_steps 28` (`--dis_i2a_2stage`)",
        "libero": f"`{_E}/libero/model_wrapper_emu.py` `EmuVLAModel_i_ia_dis_2stage`: image_steps 64, action_steps 24",
        "simpler": "no two-stage decoder in the SimplerEnv wrapper; CALVIN's values",
    },
    "chunk": {
        "calvin": f"`{_E}/calvin/evaluate_ddp-emu.py` `--action_chunk 10`; training `--action_frames 10`",
        "libero": f"`{_E}/libero/evaluate_libero_emu_ddp.py` `--action_chunk 10`",
        "simpler": f"`{_E}/simpler/model_wrapper.py` `EmuVLAInference_dis`: `action_chunk` 10; training "
                   "`train_simplerenv_bridge_video_bid_mi.sh` `--action_frames 10`",
        "simpler-t5": "training `train_simplerenv_bridge_video.sh` `--action_frames 5`; paper: Bridge chunk 5",
    },
    "action_len": {
        "calvin": f"`{_E}/calvin/model_wrapper_emu_dis.py`: `make_mask(..., new_action_len=70)`",
        "libero": f"`{_E}/libero/evaluate_libero_emu_ddp.py` `--max_action_len 70`",
        "simpler": f"`{_E}/simpler/model_wrapper.py`: `new_action_len` 72; training `--max_action_len 72`",
    },
    "fast_tokenizer": {
        "calvin": "`scripts/simulator/calvin/train_calvin_abcd_video_i-ia_bid_mi.sh` (`pretrain/` of the release)",
        "libero": f"`{_R}/libero/run_eval_libero_univla_dis_*_mutilgpu.sh` `--action_tokenizer` (`pretrain/`)",
        "simpler": f"`{_R}/bridege/bridge_univla_dis_a10.bash` `fast_path` (not in the release)",
        "simpler-t5": f"`{_R}/bridege/bridge_univla_dis.bash` `fast_path` (not in the release)",
    },
    "header_chars": {
        "calvin": f"`{_E}/calvin/model_wrapper_emu_dis.py` `allowed_image_token_ids`: ids 16, 9, 15, 17, 20",
        "libero": f"`{_E}/libero/model_wrapper_emu.py` `allowed_image_token_ids`: ids 9, 15-20",
        "simpler": f"`{_E}/simpler/model_wrapper.py` `allowed_image_token_ids`: ids 9, 15-21",
    },
    "gripper_threshold": {
        "calvin": f"`{_E}/calvin/model_wrapper_emu_dis.py`: gripper > 0 -> 1 else -1",
        "libero": f"`{_E}/libero/model_wrapper_emu.py`: gripper > 0 -> 1 else -1",
        "simpler": f"`{_E}/simpler/model_wrapper.py` `transform_action`: `open_gripper > 0.5` (late-close count 1)",
    },
    "rotation": {
        "simpler": f"`{_E}/simpler/model_wrapper.py` `transform_action`: `euler2axangle(roll, pitch, yaw)` "
                   "(transforms3d, axes sxyz)",
    },
    "views": {
        "calvin": "static 200x200 -> 25x25, gripper 84->80x80 -> 10x10 (min_pixels 80*80)",
        "libero": f"`{_E}/libero/model_wrapper_emu.py`: img 200x200, wrist 80x80, both flipped 180 degrees",
        "simpler": f"`{_E}/simpler/model_wrapper.py` `EmuVLAInference_dis`: `image_size=(200,200)`, no wrist view",
    },
}
COMMON_SOURCES = {
    "seed": "every wrapper: `torch.Generator(device).manual_seed(42)` at each policy call",
    "id_temperature": "`denoise_image`/`denoise_action` return the annealed temperature and the action phase "
                      "starts from it (0 after the image phase); both phases draw from one generator",
}


def suite_key(name: str | None) -> str | None:
    """'calvin' / 'libero' / 'simpler' from a suite or preset name (``libero_spatial`` -> ``libero``)."""
    if not name:
        return None
    name = name.lower()
    for key in ("calvin", "libero", "simpler"):
        if name.startswith(key):
            return key
    if name.startswith("bridge") or name.startswith("widowx"):
        return "simpler"
    return None


def settings_for(name: str | None) -> SuiteSettings:
    """A preset by exact name (``libero-96``), else the suite's default preset; CALVIN when unknown."""
    if name and name.lower() in PRESETS:
        return PRESETS[name.lower()]
    key = suite_key(name)
    if name and key is None:
        raise VlaBenchError(f"udvla: unknown suite or preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[key or "calvin"]
