"""Where simulator assets come from: $VLA_BENCH_ASSETS, then the user cache; checksums; fetch."""
from __future__ import annotations

import hashlib
import os
import shutil
import tarfile
import tempfile
import urllib.request
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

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


@lru_cache(maxsize=4096)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_file(path: Path | str) -> str:
    """SHA-256 of a file, cached per process by (path, size, mtime)."""
    st = os.stat(path)
    return _sha256(str(path), st.st_size, st.st_mtime_ns)


def verify(pack: AssetPack, folder: Path) -> dict[str, str]:
    """Check the pinned checksums; return {relative path: sha256}. Raises on a mismatch."""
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
        if dest.exists():
            shutil.rmtree(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(staging), dest)
    progress(f"assets {name!r} ready in {dest}")
    return dest
