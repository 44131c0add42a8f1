"""The ``calvin`` asset pack: official data files of mees/calvin_env @797142c and mees/calvin @fa03f01.

Layout (spec §0): ``data/`` (URDFs, meshes, textures), ``conf/`` (scene/robot/camera/task YAMLs),
``annotations/`` (language), both MIT licence files. No simulator import here.
"""
from __future__ import annotations

from pathlib import Path

from vla_bench.assets import ArchivePart, AssetPack, protocol_digest, register_pack, resolve, verify

CALVIN_ENV_COMMIT = "797142c588c21e76717268b7b430958dbd13bf48"
CALVIN_COMMIT = "fa03f01f19c65920e18cf37398a9ce859274af76"

# SHA-256 of the key files (spec §8); these define "the official data" for a run manifest.
CHECKSUMS = {
    "conf/scene/calvin_scene_D.yaml": "f4515e439dd6b2edb55369ed421d2e47088543655970e049e5ffe760c1448c11",
    "conf/robot/panda.yaml": "05458ad7e3e9b90fe506a421e6598b2f326029551a708a0f68f554aaea8e9ff3",
    "conf/robot/panda_longer_finger.yaml": "c63cf96f0bc652a5ebac0ce24d49d5845818e9a39b17736e1741f36edc32fe8e",
    "conf/cameras/cameras/static.yaml": "0b0a599edb0954542ddd8c42fc633e10997153ae9ebf411407108fb611f1e358",
    "conf/cameras/cameras/gripper.yaml": "c57955f0a22affcc8a37d33e547cc98338672e5d62e57b071ef524ea12ff5c18",
    "conf/tasks/new_playtable_tasks.yaml": "6e905de3ca05118efdd8a51f8a7756ec6e61ffdb2b9b6a2843f0b7e0e9e51dcf",
    "annotations/new_playtable_validation.yaml": "d14b0bf960f65158c5815b10ff11d2464073f26ac9b62c9f54e5c90ca352ccfa",
    "annotations/new_playtable.yaml": "c37dcb23fa8d57614e6e4f53e9dea6b8829e3621d8eb1aef43244729eedfbf9b",
    "data/calvin_table_D/urdf/calvin_table_D.urdf": "b1068f81ec0af69cc784e9d42610fb83ea63ec150997d74a8a9b4e2c87d057f3",
    "data/franka_panda/panda_longer_finger.urdf": "264bbb28f54af13f9392f5a2a3ee8e9be2e9dfc3a9231cf4f9147b6acc8d7ab9",
    "data/blocks/block_red_middle.urdf": "0858ed14985658312e0d4385af2a3c0456800b8db6c9a84c05a876d6effc4b31",
    "data/blocks/block_blue_small.urdf": "932df4c1cd498aa1980534af1b0ee4c437be6d89bae68a6bebadd5566e44e04c",
    "data/blocks/block_pink_big.urdf": "7655ebb6197ac16a6be6e24bbdcf108f9bef5e5c907acf905d0f59d84c71b4b1",
    "data/plane/plane.urdf": "842946359ab25d861591d9fe27169f910c525501413313a75026eb91d99f3c43",
}

REQUIRED = tuple(sorted(set(CHECKSUMS) | {
    *(f"conf/scene/calvin_scene_{s}.yaml" for s in "ABCD"),
    *(f"data/calvin_table_{s}/urdf/calvin_table_{s}.urdf" for s in "ABCD"),
    "LICENSE.calvin", "LICENSE.calvin_env",
}))

# Every file of the pack (229): regenerate with `vla-bench assets manifest calvin` after an intended change.
MANIFEST = str(Path(__file__).with_name("calvin.manifest.json"))

PACK = AssetPack(
    name="calvin",
    required=REQUIRED,
    checksums=CHECKSUMS,
    manifest=MANIFEST,
    fix="re-fetch the pinned upstream files with `vla-bench assets fetch calvin` (into the user cache; unset "
        "VLA_BENCH_ASSETS or point it elsewhere to use them), or restore the file from "
        f"github.com/mees/calvin_env @{CALVIN_ENV_COMMIT[:7]}",
    parts=(
        ArchivePart(
            url=f"https://github.com/mees/calvin_env/archive/{CALVIN_ENV_COMMIT}.tar.gz",
            sha256=None,  # GitHub archives are not byte-stable; the per-file checksums are verified instead
            copies=(("data", "data"), ("conf", "conf"), ("LICENSE", "LICENSE.calvin_env")),
            exclude=("config_data_collection.yaml", "config_rendering.yaml", "digit_sensor", "recorder",
                     "vr_input"),
        ),
        ArchivePart(
            url=f"https://github.com/mees/calvin/archive/{CALVIN_COMMIT}.tar.gz",
            sha256=None,
            copies=(("calvin_models/conf/annotations", "annotations"), ("LICENSE", "LICENSE.calvin")),
        ),
    ),
    note=f"Upstream: github.com/mees/calvin_env @{CALVIN_ENV_COMMIT[:7]} (data/, conf/) and "
         f"github.com/mees/calvin @{CALVIN_COMMIT[:7]} (annotations); MIT, data/franka_panda Apache-2.0.",
)
register_pack(PACK)


def calvin_root() -> Path:
    """The resolved ``.../calvin`` asset folder (raises a VlaBenchError saying what to do if missing)."""
    return resolve(PACK)


def checksums() -> dict[str, str]:
    """Verified {relative path: sha256} of the key files (raises on a mismatch)."""
    return verify(PACK, calvin_root())


def protocol_checksums() -> dict[str, str]:
    """What the protocol records: the key files' checksums and ``calvin/manifest``, the digest of all 229
    files, each checked against the committed manifest (a VlaBenchError naming any file that differs)."""
    root = calvin_root()
    return {**protocol_digest(PACK), **verify(PACK, root)}
