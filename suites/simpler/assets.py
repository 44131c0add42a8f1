"""The ManiSkill asset pack (robot + Bridge real2sim scenes) and stand-in detection. No simulator import."""
from __future__ import annotations

import os
from pathlib import Path

from vla_bench.assets import AssetPack, register_pack, resolve, sha256_file, verify_pack
from vla_bench.types import VlaBenchError

BRIDGE = "data/tasks/bridge_v2_real2sim_dataset"
ROBOT = "data/robots/widowx"
_MODELS = ("bridge_spoon_generated_modified", "table_cloth_generated_shorter", "bridge_carrot_generated_modified",
           "bridge_plate_objaverse_larger", "baked_green_cube_3cm", "baked_yellow_cube_3cm", "eggplant",
           "dummy_sink_target_plane", "sink")

# Files whose checksums the protocol records (small; they decide scene geometry and the overlay photos).
KEY_FILES = (
    f"{ROBOT}/wx250s.urdf",
    f"{BRIDGE}/custom/info_bridge_custom_v0.json",
    f"{BRIDGE}/custom/info_bridge_custom_baked_tex_v0.json",
    f"{BRIDGE}/real_inpainting/bridge_real_eval_1.png",
    f"{BRIDGE}/real_inpainting/bridge_sink.png",
    f"{BRIDGE}/stages/bridge_table_1_v1.glb",
    f"{BRIDGE}/stages/bridge_table_1_v2.glb",
)

# The three files that are generated stand-ins in the shared development assets (see its README):
# the two stages are ~1 kB slabs (upstream: scanned meshes of many MB); the eggplant visual is a copy of its collision.
_STANDIN_SHA256 = {
    f"{BRIDGE}/stages/bridge_table_1_v1.glb": "78decc40743b91984623ab191d9dfbb5c762bdec8ac4137e850a751dfd06825a",
    f"{BRIDGE}/stages/bridge_table_1_v2.glb": "a6e55874de63bb35a3af12392d10f87ead69823d68f12053945af8f1d88a0da4",
    f"{BRIDGE}/custom/models/eggplant/textured.obj": "6e14211550ea50e24aa81e5320698e123b3058ef9e5f8f38a0fd75fb326b4bd7",
}

MANISKILL_PACK = AssetPack(
    name="maniskill",
    required=KEY_FILES + tuple(f"{BRIDGE}/custom/models/{m}/collision.obj" for m in _MODELS),
    # Every file as present in the shared tree (stand-ins included); regenerate with
    # `vla-bench assets manifest maniskill`. The stand-ins are unpinned: upstream files there are accepted
    # (their checksums then change the digest), and standin_files() still flags the stand-ins.
    manifest=str(Path(__file__).with_name("maniskill.manifest.json")),
    unpinned=tuple(_STANDIN_SHA256),
    fix="re-download the assets with ManiSkill's downloader (see `vla-bench assets show maniskill`: "
        "widowx250s and bridge_v2_real2sim) into <root>/maniskill",
    note=(
        "The simpler suite reads ManiSkill's `widowx250s` and `bridge_v2_real2sim` assets from <root>/maniskill/data. "
        "With network access, fetch them with ManiSkill's own downloader: "
        "`MS_ASSET_DIR=<root>/maniskill python -m mani_skill.utils.download_asset widowx250s -y` and the same with "
        "`bridge_v2_real2sim` (zip sha256 618512a205b4528cafecdad14b1788ed1130879f3064deb406516ed5b9c5ba92), "
        "then set VLA_BENCH_ASSETS=<root>."
    ),
)
register_pack(MANISKILL_PACK)

_STAGE_MIN_BYTES = 64 * 1024


def sha256(path: Path) -> str:
    return sha256_file(path)


def maniskill_dir() -> Path:
    """The resolved `<root>/maniskill` folder; a VlaBenchError naming what is missing otherwise."""
    return resolve(MANISKILL_PACK)


def standin_files(folder: Path) -> list[str]:
    """Relative paths of stand-in (non-upstream) files in use: known checksums, or the stand-ins' signatures."""
    found = []
    for rel, digest in _STANDIN_SHA256.items():
        path = folder / rel
        if not path.exists():
            continue  # the eggplant's upstream visual is textured.dae; no textured.obj at all is the upstream state
        if sha256(path) == digest:
            found.append(rel)
        elif rel.endswith(".glb") and path.stat().st_size < _STAGE_MIN_BYTES:
            found.append(rel)
        elif rel.endswith("textured.obj") and sha256(path) == sha256(path.with_name("collision.obj")):
            found.append(rel)
    return found


def key_checksums(folder: Path) -> dict[str, str]:
    return {rel: sha256(folder / rel) for rel in KEY_FILES if (folder / rel).exists()}


def protocol_checksums(folder: Path) -> dict[str, str]:
    """The key files' checksums and ``maniskill/manifest``, the digest of every file of the pack, each
    checked against the committed manifest (a VlaBenchError naming any file that differs)."""
    res = verify_pack(MANISKILL_PACK, {"": folder})
    return {**key_checksums(folder), f"{MANISKILL_PACK.name}/manifest": res.digest}


def use_asset_dir() -> Path:
    """Point ManiSkill at the resolved assets (MS_ASSET_DIR) before it is imported; check every directory
    ManiSkill would otherwise offer to download interactively (which dies with EOFError without a terminal)."""
    folder = maniskill_dir()
    for rel, asset_id in ((ROBOT, "widowx250s"), (BRIDGE, "bridge_v2_real2sim")):
        if not (folder / rel).is_dir():
            raise VlaBenchError(f"ManiSkill asset {asset_id!r} missing: {folder / rel} does not exist. "
                                f"{MANISKILL_PACK.note}")
    os.environ["MS_ASSET_DIR"] = str(folder)
    import sys

    ms = sys.modules.get("mani_skill")
    if ms is not None and Path(ms.ASSET_DIR).resolve() != (folder / "data").resolve():
        raise VlaBenchError(
            f"mani_skill was imported before the simpler suite set MS_ASSET_DIR (it reads {ms.ASSET_DIR}, the suite "
            f"resolved {folder}); ManiSkill fixes its asset paths at import. Create the suite's env before importing "
            f"mani_skill, or export MS_ASSET_DIR={folder}."
        )
    return folder
