"""Where simulator assets come from: $VLA_BENCH_ASSETS, then the user cache; checksums; fetch.

Every file of a pack is pinned by a manifest committed next to the suite's ``assets.py``
(``<pack>.manifest.json``: {relative path: sha256}); ``verify_pack`` checks all of them before a run and
returns one digest (the hash of the sorted manifest) that goes into the protocol fingerprint. Checksums
are cached in memory and on disk (``cache_dir("checksums")``) by (path, size, mtime_ns, inode), so a second
run only stats the files. Regenerate a manifest with ``vla-bench assets manifest NAME`` (maintainers, after
an intended change of the pinned files; this changes every fingerprint).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tarfile
import tempfile
import urllib.request
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

from vla_bench.types import VlaBenchError

ENV_VAR = "VLA_BENCH_ASSETS"


def cache_dir(kind: str = "assets") -> Path:
    """The user cache folder for ``kind`` (assets, sequences, rng states...): ``$XDG_CACHE_HOME/vla-bench``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vla-bench" / kind


@dataclass(frozen=True)
class ArchivePart:
    """One upstream archive and what to copy out of it: (path inside archive root, destination)."""

    url: str
    sha256: str | None
    copies: tuple[tuple[str, str], ...]
    exclude: tuple[str, ...] = ()


@dataclass(frozen=True)
class AssetPack:
    """An asset folder a suite needs, the files that prove it is there, and how to fetch it."""

    name: str
    required: tuple[str, ...]
    checksums: dict[str, str] = field(default_factory=dict, hash=False)
    parts: tuple[ArchivePart, ...] = ()
    note: str = ""
    # The committed {relative path: sha256} of every file of the pack (None: not pinned).
    manifest: str | None = None
    # Files whose upstream content is not pinned here (the shared tree holds stand-ins for them): a different
    # file there is not an error, but its actual checksum goes into the digest (so runs are not merged).
    unpinned: tuple[str, ...] = ()
    # Packs that do not live under the asset roots (LIBERO's installed package files): {prefix: folder}.
    layout: Callable[[], dict[str, Path]] | None = field(default=None, hash=False, compare=False)
    # What to run when files differ from the manifest.
    fix: str = ""


_PACKS: dict[str, AssetPack] = {}


def register_pack(pack: AssetPack) -> None:
    _PACKS[pack.name] = pack


def known_packs() -> dict[str, AssetPack]:
    """Every registered pack. Suites and adapters register theirs in their ``assets`` module, which the
    registry imports for every known suite/policy package (none of them imports a simulator)."""
    from vla_bench import registry

    registry.import_asset_modules()
    return dict(_PACKS)


def candidate_roots() -> list[tuple[str, Path]]:
    roots = []
    if os.environ.get(ENV_VAR):
        roots.append((f"${ENV_VAR}", Path(os.environ[ENV_VAR]).expanduser()))
    roots.append(("user cache", cache_dir()))
    return roots


def missing_files(pack: AssetPack, root: Path) -> list[str]:
    return [rel for rel in pack.required if not (root / pack.name / rel).exists()]


def resolve(pack: AssetPack) -> Path:
    """Return ``<root>/<pack.name>`` for the first root that holds the pack, else raise with what to do."""
    tried = []
    for label, root in candidate_roots():
        missing = missing_files(pack, root)
        if not missing:
            return root / pack.name
        tried.append(f"  {label}: {root / pack.name} (missing {missing[0]}{' ...' if len(missing) > 1 else ''})")
    raise VlaBenchError(
        f"assets for {pack.name!r} not found. Looked in:\n" + "\n".join(tried) + "\n"
        f"Fix: set {ENV_VAR} to a folder containing {pack.name}/ (e.g. the shared assets), "
        f"or run `vla-bench assets fetch {pack.name}` to download them into the user cache."
        + (f"\n{pack.note}" if pack.note else "")
    )


@lru_cache(maxsize=None)
def _sha256(path: str, size: int, mtime_ns: int, ino: int = 0) -> str:
    cached = _disk_cache().get(path)
    if cached and cached[:3] == [size, mtime_ns, ino]:
        return cached[3]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    digest = h.hexdigest()
    _disk_cache()[path] = [size, mtime_ns, ino, digest]
    _DIRTY.add(path)
    return digest


def sha256_file(path: Path | str) -> str:
    """SHA-256 of a file, cached by (real path, size, mtime_ns, inode) in this process and, once
    ``save_checksum_cache`` ran, on disk for the next one."""
    real = os.path.realpath(path)
    st = os.stat(real)
    return _sha256(real, st.st_size, st.st_mtime_ns, st.st_ino)


# --- the persistent checksum cache -------------------------------------------------------------------
CHECKSUM_CACHE = "sha256-v1.json"
_DISK: dict[str, list] | None = None
_DIRTY: set[str] = set()


def checksum_cache_path() -> Path:
    return cache_dir("checksums") / CHECKSUM_CACHE


def _read_cache_file(path: Path) -> dict[str, list]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}  # missing or damaged: start again (it is only a cache)
    if not isinstance(data, dict):
        return {}
    return {k: v for k, v in data.items()
            if isinstance(v, list) and len(v) == 4 and all(isinstance(x, int) for x in v[:3])
            and isinstance(v[3], str) and len(v[3]) == 64}


def _disk_cache() -> dict[str, list]:
    global _DISK
    if _DISK is None:
        _DISK = _read_cache_file(checksum_cache_path())
    return _DISK


def save_checksum_cache() -> None:
    """Merge this process's new checksums into the cache file (atomically; a failure only costs speed)."""
    if not _DIRTY:
        return
    path = checksum_cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        merged = _read_cache_file(path)
        merged.update({k: _disk_cache()[k] for k in _DIRTY if k in _disk_cache()})
        from vla_bench.fileio import atomic_write

        atomic_write(path, json.dumps(merged, separators=(",", ":"), sort_keys=True))
        _DIRTY.clear()
    except (OSError, VlaBenchError):
        pass


def clear_checksum_cache(memory_only: bool = False) -> None:
    """Forget cached checksums (tests; after editing files within one mtime tick)."""
    global _DISK
    _sha256.cache_clear()
    _DISK = {} if memory_only else None
    _DIRTY.clear()


def verify(pack: AssetPack, folder: Path) -> dict[str, str]:
    """Check the pack's key checksums; return {relative path: sha256}. Raises on a mismatch."""
    out = {}
    for rel, expected in sorted(pack.checksums.items()):
        path = folder / rel
        if not path.exists():
            raise VlaBenchError(f"asset file missing: {path}")
        got = sha256_file(path)
        if got != expected:
            raise VlaBenchError(
                f"asset checksum mismatch for {path}: expected {expected[:12]}..., got {got[:12]}... "
                f"(the files are not the pinned upstream version; re-fetch with `vla-bench assets fetch {pack.name}`)"
            )
        out[rel] = got
    return out


# --- manifests: every file of a pack ------------------------------------------------------------------
_SKIP_DIRS = {"__pycache__", ".git"}
_SKIP_SUFFIXES = (".pyc", ".pyo")


def pack_folders(pack: AssetPack) -> dict[str, Path]:
    """{prefix: folder} holding the pack's files; a VlaBenchError saying what to do when missing."""
    if pack.layout is not None:
        return {k: Path(v) for k, v in pack.layout().items()}
    return {"": resolve(pack)}


def _path_of(folders: dict[str, Path], rel: str) -> Path:
    for prefix in sorted(folders, key=len, reverse=True):
        if not prefix:
            return folders[prefix] / rel
        if rel == prefix or rel.startswith(prefix + "/"):
            return folders[prefix] / rel[len(prefix) + 1:]
    raise VlaBenchError(f"asset path {rel!r} is under none of {sorted(folders)}")


def list_files(folders: dict[str, Path]) -> list[str]:
    """Relative paths (``prefix/...``) of every regular file under the folders (no bytecode, no dot-files)."""
    out = []
    for prefix, folder in folders.items():
        folder = Path(folder)
        if folder.is_file():
            out.append(prefix)
            continue
        for dirpath, dirnames, filenames in os.walk(folder, followlinks=True):
            dirnames[:] = sorted(d for d in dirnames if d not in _SKIP_DIRS and not d.startswith("."))
            for name in filenames:
                if name.startswith(".") or name.endswith(_SKIP_SUFFIXES):
                    continue
                rel = Path(dirpath, name).relative_to(folder).as_posix()
                out.append(f"{prefix}/{rel}" if prefix else rel)
    return sorted(out)


def digest(manifest: dict[str, str]) -> str:
    """One SHA-256 over a sorted {relative path: sha256} mapping (what the protocol fingerprint holds)."""
    text = json.dumps(dict(sorted(manifest.items())), separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def load_manifest(pack: AssetPack) -> dict[str, str]:
    if not pack.manifest:
        raise VlaBenchError(f"asset pack {pack.name!r} has no manifest")
    path = Path(pack.manifest)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise VlaBenchError(f"the checksum manifest of asset pack {pack.name!r} is missing: {path} "
                            f"(reinstall vla-bench, or regenerate it with `vla-bench assets manifest {pack.name}`)")
    except (OSError, ValueError) as exc:
        raise VlaBenchError(f"the checksum manifest of asset pack {pack.name!r} is unreadable: {path}: {exc}")
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise VlaBenchError(f"the checksum manifest {path} must be a JSON object {{relative path: sha256}}")
    return data


def build_pack_manifest(pack: AssetPack, folders: dict[str, Path] | None = None) -> dict[str, str]:
    """{relative path: sha256} of every file of the pack as it is here."""
    folders = folders or pack_folders(pack)
    out = {rel: sha256_file(_path_of(folders, rel)) for rel in list_files(folders)}
    save_checksum_cache()
    return out


def write_pack_manifest(pack: AssetPack, folders: dict[str, Path] | None = None) -> Path:
    if not pack.manifest:
        raise VlaBenchError(f"asset pack {pack.name!r} declares no manifest file")
    data = build_pack_manifest(pack, folders)
    path = Path(pack.manifest)
    path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    return path


@dataclass(frozen=True)
class PackCheck:
    """What ``check_pack`` found: files checked, the digest, the unpinned files that differ, the bad files."""

    name: str
    files: int
    digest: str
    unpinned_differ: tuple[str, ...] = ()
    bad: tuple[tuple[str, str], ...] = ()  # (path, reason)


def check_pack(pack: AssetPack, folders: dict[str, Path] | None = None) -> PackCheck:
    """Check every file of the pack's manifest (all of them, never stopping at the first bad one)."""
    expected = load_manifest(pack)
    folders = folders or pack_folders(pack)
    actual, bad, differ = {}, [], []
    for rel, want in sorted(expected.items()):
        path = _path_of(folders, rel)
        try:
            got = sha256_file(path)
        except FileNotFoundError:
            got = None
        except OSError as exc:
            bad.append((str(path), f"unreadable ({exc.strerror or exc})"))
            continue
        if rel in pack.unpinned:
            actual[rel] = got or "absent"
            if got != want:
                differ.append(rel)
            continue
        if got is None:
            bad.append((str(path), "missing"))
        elif got != want:
            size = path.stat().st_size
            what = "empty (0 bytes)" if size == 0 else f"modified ({size} bytes)"
            bad.append((str(path), f"{what}: sha256 {got[:12]}..., pinned {want[:12]}..."))
        actual[rel] = got
    save_checksum_cache()
    return PackCheck(pack.name, len(expected), digest(actual), tuple(differ), tuple(bad))


def verify_pack(pack: AssetPack, folders: dict[str, Path] | None = None, show: int = 5) -> PackCheck:
    """``check_pack`` that raises a VlaBenchError naming the first bad files and how to fix them."""
    res = check_pack(pack, folders)
    if res.bad:
        lines = [f"  {p}: {why}" for p, why in res.bad[:show]]
        if len(res.bad) > show:
            lines.append(f"  ... and {len(res.bad) - show} more (`vla-bench assets verify {pack.name}` lists all)")
        fix = pack.fix or (f"re-fetch the pinned files with `vla-bench assets fetch {pack.name}`" if pack.parts
                           else "reinstall or re-download the pinned files")
        raise VlaBenchError(
            f"asset pack {pack.name!r}: {len(res.bad)} of {res.files} files differ from the pinned checksums "
            f"({pack.manifest}):\n" + "\n".join(lines) + f"\nFix: {fix}. No episode was run: results made "
            "with other files would not be comparable."
        )
    return res


def protocol_digest(pack: AssetPack) -> dict[str, str]:
    """{"<pack>/manifest": digest} of a verified pack, for ``EvalProtocol.asset_checksums``."""
    return {f"{pack.name}/manifest": verify_pack(pack).digest}


def fetch(name: str, dest_root: Path | None = None, progress=print) -> Path:
    """Download a pack from upstream at its pinned commit into the user cache (or dest_root)."""
    packs = known_packs()
    if name not in packs:
        raise VlaBenchError(f"unknown asset pack {name!r}; known: {', '.join(sorted(packs)) or '(none)'}")
    pack = packs[name]
    if not pack.parts:
        raise VlaBenchError(f"asset pack {name!r} has no upstream source to fetch from. {pack.note}")
    dest = (dest_root or cache_dir()) / pack.name
    with tempfile.TemporaryDirectory() as tmp:
        staging = Path(tmp) / "staging"
        for i, part in enumerate(pack.parts):
            archive = Path(tmp) / f"part{i}.tar.gz"
            progress(f"downloading {part.url}")
            try:
                urllib.request.urlretrieve(part.url, archive)
            except OSError as exc:
                raise VlaBenchError(f"download failed for {part.url}: {exc} (no network?)") from exc
            if part.sha256 and sha256_file(archive) != part.sha256:
                raise VlaBenchError(f"checksum mismatch for {part.url}")
            unpack = Path(tmp) / f"unpack{i}"
            with tarfile.open(archive) as tar:
                tar.extractall(unpack, filter="data")
            (top,) = list(unpack.iterdir())
            for src, dst in part.copies:
                s, d = top / src, staging / dst
                if s.is_dir():
                    shutil.copytree(s, d, dirs_exist_ok=True,
                                    ignore=shutil.ignore_patterns(*part.exclude) if part.exclude else None)
                else:
                    d.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(s, d)
        verify(pack, staging)
        if pack.manifest:
            verify_pack(pack, {"": staging})
        if dest.exists():
            shutil.rmtree(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(staging), dest)
    progress(f"assets {name!r} ready in {dest}")
    return dest
