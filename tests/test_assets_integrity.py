"""Every asset file a suite loads is pinned by a committed manifest and checked before any episode
(issue #13 item 2): a modified file stops the run naming the file; the digest is in the fingerprint."""
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import pytest

from vla_bench import assets as core
from vla_bench.cli import main
from vla_bench.runner import EvalConfig, prepare
from vla_bench.types import VlaBenchError

SHARED = Path(os.environ.get("VLA_BENCH_ASSETS", Path(__file__).resolve().parents[2] / "shared" / "assets"))
needs_shared = pytest.mark.skipif(not (SHARED / "calvin").exists(), reason="shared assets not available")
DRAWER = "data/calvin_table_D/meshes/drawer_link_vhacd2.obj"


def linked_copy(src: Path, dst: Path, real: tuple[str, ...] = ()) -> Path:
    """A copy of an asset tree made of symlinks (fast), with real copies of the files in ``real``."""
    for path in src.rglob("*"):
        if path.is_file():
            rel = path.relative_to(src).as_posix()
            out = dst / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            if rel in real:
                shutil.copy2(path, out)
            else:
                out.symlink_to(path)
    return dst


@pytest.fixture
def calvin_copy(tmp_path, monkeypatch):
    root = tmp_path / "assets"
    linked_copy(SHARED / "calvin", root / "calvin", real=(DRAWER, "conf/robot/panda.yaml"))
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(root))
    return root / "calvin"


@needs_shared
def test_every_calvin_file_is_pinned():
    from vla_bench.suites.calvin import assets

    manifest = core.load_manifest(assets.PACK)
    files = sorted(p.relative_to(SHARED / "calvin").as_posix() for p in (SHARED / "calvin").rglob("*") if p.is_file())
    assert sorted(manifest) == files and len(files) == 229
    assert all(manifest[k] == v for k, v in assets.CHECKSUMS.items())  # the 14 key files agree


@needs_shared
def test_emptied_calvin_mesh_fails_verify_and_stops_the_run(calvin_copy, tmp_path, capsys):
    (calvin_copy / DRAWER).write_bytes(b"")
    assert main(["assets", "verify", "calvin"]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and f"{DRAWER}: empty (0 bytes)" in out and "vla-bench assets fetch calvin" in out
    assert main(["eval", "--suite", "calvin", "--policy", "calvin-expert", "--episodes", "1", "--workers", "0",
                 "--results-dir", str(tmp_path / "res"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert DRAWER in err and "Fix: re-fetch" in err and "No episode was run" in err and "Traceback" not in err
    assert not (tmp_path / "res").exists()  # before any episode, before the run directory


@needs_shared
def test_modified_file_is_named_even_with_a_warm_cache(calvin_copy):
    from vla_bench.suites.calvin import assets

    clean = assets.protocol_checksums()["calvin/manifest"]
    assert clean == core.digest(core.load_manifest(assets.PACK))  # the digest is the hash of the sorted manifest
    path = calvin_copy / "conf/robot/panda.yaml"
    st = path.stat()
    path.write_bytes(path.read_bytes().replace(b"0", b"1", 1))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    with pytest.raises(VlaBenchError, match="conf/robot/panda.yaml: modified"):
        assets.protocol_checksums()


@needs_shared
def test_protocol_fingerprint_holds_the_asset_digest(monkeypatch):
    from vla_bench import registry
    from vla_bench.suites.calvin import assets

    monkeypatch.setenv("VLA_BENCH_ASSETS", str(SHARED))
    proto = registry.make_suite("calvin").protocol("D_D")
    assert proto.asset_checksums["calvin/manifest"] == core.digest(core.load_manifest(assets.PACK))
    other = dataclasses.replace(proto, asset_checksums={**proto.asset_checksums, "calvin/manifest": "0" * 64})
    assert other.fingerprint() != proto.fingerprint()
    manifest = prepare(EvalConfig(suite="calvin", policy="calvin-expert", episodes=1))[4]
    assert manifest.asset_checksums["calvin/manifest"] == proto.asset_checksums["calvin/manifest"]


@needs_shared
def test_second_verify_reads_the_disk_cache_not_the_files(tmp_path, monkeypatch):
    from vla_bench.suites.calvin import assets

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(SHARED))
    core.clear_checksum_cache()
    t0 = time.perf_counter()
    first = core.verify_pack(assets.PACK)
    cold = time.perf_counter() - t0
    assert core.checksum_cache_path().exists()
    core.clear_checksum_cache()  # a new process: memory empty, disk cache kept

    def no_reading(*a, **k):
        raise AssertionError("a file was re-hashed")

    monkeypatch.setattr(core, "open", no_reading, raising=False)
    t0 = time.perf_counter()
    second = core.verify_pack(assets.PACK)
    warm = time.perf_counter() - t0
    assert second == first and first.files == 229
    print(f"calvin verify: cold {cold * 1000:.0f} ms, from the disk cache {warm * 1000:.0f} ms")
    monkeypatch.undo()
    core.clear_checksum_cache()


@needs_shared
def test_maniskill_standins_are_pinned_but_still_flagged(tmp_path, monkeypatch):
    from vla_bench.suites.simpler import assets, protocol

    manifest = core.load_manifest(assets.MANISKILL_PACK)
    files = sorted(p.relative_to(SHARED / "maniskill").as_posix() for p in (SHARED / "maniskill").rglob("*")
                   if p.is_file())
    assert sorted(manifest) == files and set(assets._STANDIN_SHA256) <= set(manifest)
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(SHARED))
    sums, devs, warnings = protocol.asset_state()
    assert sums["maniskill/manifest"] == core.digest(manifest) and devs and "stand-in" in devs[0] and warnings
    # an upstream stage in place of the stand-in is accepted, but changes the digest (no merge with stand-in runs)
    stage = f"{assets.BRIDGE}/stages/bridge_table_1_v1.glb"
    root = tmp_path / "a"
    linked_copy(SHARED / "maniskill", root / "maniskill", real=(stage, assets.ROBOT + "/wx250s.urdf"))
    (root / "maniskill" / stage).write_bytes(b"glTF" + b"\0" * 100_000)
    monkeypatch.setenv("VLA_BENCH_ASSETS", str(root))
    sums2, devs2, _ = protocol.asset_state()
    assert sums2["maniskill/manifest"] != sums["maniskill/manifest"] and "bridge_table_1_v1" not in devs2[0]
    # a pinned file that differs stops it
    (root / "maniskill" / assets.ROBOT / "wx250s.urdf").write_text("<robot/>")
    with pytest.raises(VlaBenchError, match="wx250s.urdf: modified"):
        protocol.asset_state()


def test_libero_package_files_are_pinned_and_checked(tmp_path):
    pytest.importorskip("libero.libero")
    from vla_bench.suites.libero import assets

    res = core.verify_pack(assets.PACK)
    folders = assets.layout()
    assert res.files == len(core.list_files(folders)) > 1000
    manifest = core.load_manifest(assets.PACK)
    assert any(k.startswith("bddl_files/libero_spatial/") for k in manifest)
    assert any(k.startswith("init_files/libero_10/") for k in manifest)
    assert any(k.startswith("assets/scenes/") and k.endswith(".xml") for k in manifest)
    assert "robosuite/robots/panda/robot.xml" in manifest
    assert assets.protocol_checksums() == {"libero/manifest": core.digest(manifest)}
    # one BDDL file modified: named
    bddl = folders["bddl_files/libero_spatial"]
    copy = linked_copy(bddl, tmp_path / "spatial", real=(sorted(p.name for p in bddl.iterdir())[0],))
    victim = sorted(copy.iterdir())[0]
    victim.write_text(victim.read_text() + "\n; edited\n")
    broken = dataclasses.replace(assets.PACK, layout=lambda: {**folders, "bddl_files/libero_spatial": copy})
    with pytest.raises(VlaBenchError, match=f"{victim.name}: modified.*\n.*Fix: reinstall LIBERO"):
        core.verify_pack(broken)


def test_manifest_command_rewrites_a_pack_manifest(tmp_path, capsys):
    (tmp_path / "pack" / "sub").mkdir(parents=True)
    (tmp_path / "pack" / "a.txt").write_text("a")
    (tmp_path / "pack" / "sub" / "b.bin").write_bytes(b"\0")
    (tmp_path / "pack" / "sub" / "x.pyc").write_bytes(b"\0")
    pack = core.AssetPack(name="test-pack", required=(), manifest=str(tmp_path / "test-pack.manifest.json"),
                          layout=lambda: {"": tmp_path / "pack"})
    core.register_pack(pack)
    try:
        assert main(["assets", "manifest", "test-pack"]) == 0
        assert sorted(json.loads(Path(pack.manifest).read_text())) == ["a.txt", "sub/b.bin"]
        assert main(["assets", "verify", "test-pack"]) == 0
        assert "2 files ok" in capsys.readouterr().out
        (tmp_path / "pack" / "a.txt").write_text("changed")
        assert main(["assets", "verify", "test-pack"]) == 1
        assert "a.txt: modified" in capsys.readouterr().out
    finally:
        core._PACKS.pop("test-pack", None)
