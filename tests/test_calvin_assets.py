"""The calvin asset pack: resolution, checksums, and the fetch layout (offline: file:// archives shaped
like GitHub's, built from the shared assets)."""
import dataclasses
import os
import tarfile
from pathlib import Path

import pytest

from vla_bench import assets as core
from vla_bench.suites.calvin import assets
from vla_bench.types import VlaBenchError

SHARED = Path(os.environ.get("VLA_BENCH_ASSETS",
                             Path(__file__).resolve().parents[2] / "shared" / "assets")) / "calvin"
pytestmark = pytest.mark.skipif(not SHARED.exists(), reason="shared CALVIN assets not available")


def test_pack_resolves_and_verifies(monkeypatch):
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(SHARED.parent))
    assert assets.calvin_root() == SHARED
    sums = assets.checksums()
    assert len(sums) == 14 and sums["data/plane/plane.urdf"].startswith("84294635")
    assert "calvin" in core.known_packs()


def test_missing_assets_say_what_to_do(monkeypatch, tmp_path):
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    with pytest.raises(VlaBenchError, match="vla-bench assets fetch calvin"):
        assets.calvin_root()


def _fake_archive(path: Path, top: str, members: dict[str, Path]) -> str:
    with tarfile.open(path, "w:gz") as tar:
        for arcname, src in members.items():
            tar.add(src, arcname=f"{top}/{arcname}")
    return path.as_uri()


def test_fetch_layout_matches_the_shared_tree(tmp_path):
    extra = tmp_path / "extra"
    (extra / "vr_input").mkdir(parents=True)
    (extra / "vr_input" / "vr.yaml").write_text("x: 1\n")
    (extra / "config_rendering.yaml").write_text("x: 1\n")
    env_url = _fake_archive(tmp_path / "env.tar.gz", f"calvin_env-{assets.CALVIN_ENV_COMMIT}", {
        "data": SHARED / "data", "conf": SHARED / "conf", "conf/vr_input": extra / "vr_input",
        "conf/config_rendering.yaml": extra / "config_rendering.yaml", "LICENSE": SHARED / "LICENSE.calvin_env"})
    calvin_url = _fake_archive(tmp_path / "calvin.tar.gz", f"calvin-{assets.CALVIN_COMMIT}", {
        "calvin_models/conf/annotations": SHARED / "annotations", "LICENSE": SHARED / "LICENSE.calvin"})
    env_part, calvin_part = assets.PACK.parts
    pack = dataclasses.replace(assets.PACK, name="calvin-fetch-test", parts=(
        dataclasses.replace(env_part, url=env_url), dataclasses.replace(calvin_part, url=calvin_url)))
    core.register_pack(pack)
    dest = core.fetch("calvin-fetch-test", dest_root=tmp_path / "cache", progress=lambda *_: None)
    got = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    want = sorted(str(p.relative_to(SHARED)) for p in SHARED.rglob("*") if p.is_file())
    assert got == want and len(got) == 229
    assert core.verify(assets.PACK, dest) == core.verify(assets.PACK, SHARED)
    assert not core.missing_files(pack, dest.parent)
