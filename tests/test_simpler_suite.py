"""SimplerEnv suite metadata, protocol and error paths (no simulator needed except where noted)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from vla_bench.registry import make_suite
from vla_bench.suite import EnvConfig
from vla_bench.types import VlaBenchError

pytestmark = pytest.mark.simpler

# The shared assets beside the repository unless VLA_BENCH_ASSETS says otherwise (as the Makefile does).
SHARED = Path(os.environ.get("VLA_BENCH_ASSETS") or Path(__file__).resolve().parents[2] / "shared" / "assets")
TASKS = ["PutSpoonOnTableClothInScene-v1", "PutCarrotOnPlateInScene-v1",
         "StackGreenCubeOnYellowCubeBakedTexInScene-v1", "PutEggplantInBasketScene-v1"]


def test_official_episodes_ids_seeds_and_limits():
    suite = make_suite("simpler")
    eps = suite.episodes()
    assert suite.tasks(suite.default_split) == TASKS
    assert len(eps) == 96 and [e.index for e in eps] == list(range(96))
    assert len({e.episode_id for e in eps}) == 96
    for task in TASKS:
        mine = [e for e in eps if e.task == task]
        assert [e.init_state["episode_id"] for e in mine] == list(range(24))
        assert [e.seed for e in mine] == list(range(24))
        assert {e.max_steps for e in mine} == {120 if "Eggplant" in task else 60}
    # MS3 eggplant: 8 positions x 8 orientations; ids 0-23 cover positions 0-2 only
    egg = [e for e in eps if "Eggplant" in e.task]
    assert {e.init_state["position_index"] for e in egg} == {0, 1, 2}
    carrot2 = next(e for e in eps if e.task == TASKS[1] and e.init_state["episode_id"] == 3)
    assert (carrot2.init_state["position_index"], carrot2.init_state["orientation_index"]) == (1, 1)


def test_eggplant_full_layouts_is_an_option_and_a_deviation():
    full = make_suite("simpler", eggplant_full_layouts=True)
    egg = [e for e in full.episodes() if "Eggplant" in e.task]
    assert [e.init_state["episode_id"] for e in egg] == list(range(64))
    assert any("eggplant_full_layouts" in d for d in full.protocol().deviations)
    assert not any("eggplant_full_layouts" in d for d in make_suite("simpler").protocol().deviations)
    assert full.protocol().fingerprint() != make_suite("simpler").protocol().fingerprint()


def test_protocol_marks_stand_in_assets(tmp_path, monkeypatch):
    src = SHARED / "maniskill"
    if not src.exists():
        pytest.skip("shared ManiSkill assets not available")
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(SHARED))
    dev = " ".join(make_suite("simpler").protocol().deviations)
    for name in ("bridge_table_1_v1.glb", "bridge_table_1_v2.glb", "eggplant/textured.obj"):
        assert name in dev
    # a tree with an upstream-sized stage and no eggplant textured.obj is not marked for those files
    root = tmp_path / "assets"
    shutil.copytree(src, root / "maniskill", ignore=shutil.ignore_patterns("meshes_wx250s", "*.png"))
    stage = root / "maniskill/data/tasks/bridge_v2_real2sim_dataset/stages/bridge_table_1_v1.glb"
    stage.chmod(0o644)
    stage.write_bytes(os.urandom(200_000))
    (root / "maniskill/data/tasks/bridge_v2_real2sim_dataset/custom/models/eggplant/textured.obj").unlink()
    from vla_bench.suites.simpler.assets import standin_files

    found = standin_files(root / "maniskill")
    assert found == ["data/tasks/bridge_v2_real2sim_dataset/stages/bridge_table_1_v2.glb"]


def test_unknown_split_task_and_options():
    suite = make_suite("simpler")
    with pytest.raises(VlaBenchError, match="unknown split 'google_robot'"):
        suite.episodes("google_robot")
    with pytest.raises(VlaBenchError, match="unknown task 'OpenDrawer-v1'"):
        suite.episodes_per_task("OpenDrawer-v1")
    with pytest.raises(VlaBenchError, match="success_mode"):
        make_suite("simpler", success_mode="sometimes")
    with pytest.raises(VlaBenchError, match="no option"):
        make_suite("simpler", eggplant_layouts=True)


def test_missing_assets_raise_before_maniskill_prompts(tmp_path, monkeypatch):
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(tmp_path / "empty"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    suite = make_suite("simpler")
    assert len(suite.episodes()) == 96  # listing needs no assets
    assert any("assets not found" in d for d in suite.protocol().deviations)
    with pytest.raises(VlaBenchError) as err:
        suite.make_env(EnvConfig(cameras=()))
    msg = str(err.value)
    assert "maniskill" in msg and "VLA_BENCH_ASSETS" in msg and "download_asset" in msg
