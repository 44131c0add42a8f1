"""Writing files so that a failure (a full disk, a read-only folder, a kill) never leaves a torn one.

* ``atomic_write(path, data)``: the whole new content or the old one, never a mix, never an empty file. The
  data goes to a temporary file in the same folder, is fsynced and renamed over ``path`` (``os.replace``); the
  temporary file is removed on any failure. Every file vla-bench writes whole goes through it.
* ``append_whole(fd, data, path)``: one record appended to an open file, fsynced; on a failure the file is
  cut back to its previous length, so the previous content stays intact and no line is torn.

A failure to write is raised as ``WriteError``, a ``VlaBenchError`` (not an ``OSError``: code that takes an
OSError for a dead worker pipe must not take a full disk for one) whose one-line message names the file, its
folder and, for a full disk, the free space left there; ``errno`` and ``filename`` are kept.

``read_json(path, what)`` is the reading side: a JSON object, or a one-line error naming the file and the damage.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable, Union

from vla_bench.types import VlaBenchError

Data = Union[bytes, str, Callable[[BinaryIO], None]]


class WriteError(VlaBenchError):
    """A file could not be written; the message says which, where, and why (free space for a full disk)."""

    def __init__(self, message: str, err: int | None = None, path: str | os.PathLike | None = None):
        super().__init__(message)
        self.errno, self.filename = err, None if path is None else str(path)


def _size(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} bytes"  # pragma: no cover


def free_space(folder: str | os.PathLike) -> str:
    try:
        return _size(shutil.disk_usage(folder).free)
    except OSError:
        return "unknown"


def write_error(exc: OSError, path: str | os.PathLike, what: str = "") -> WriteError:
    """``exc`` (raised writing ``path``) as a one-line ``WriteError`` naming the file, folder and cause."""
    if isinstance(exc, WriteError):
        return exc
    path = Path(path)
    folder = path.parent if not path.is_dir() else path
    what = f" ({what})" if what else ""
    code = exc.errno
    if code in (errno.ENOSPC, errno.EDQUOT):
        why = (f"no space left on the device of {folder} ({free_space(folder)} free"
               f"{'; quota exceeded' if code == errno.EDQUOT else ''}); free some space or use another folder")
    elif code == errno.EROFS:
        why = f"{folder} is on a read-only file system; use a folder you can write"
    elif code in (errno.EACCES, errno.EPERM):
        why = f"permission denied in {folder} (read-only or not yours); use a folder you can write"
    else:
        why = f"{exc.strerror or exc} (in {folder})"
    return WriteError(f"cannot write {path}{what}: {why}", code, path)


_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: str | os.PathLike, data: Data, what: str = "") -> Path:
    """Replace ``path`` with ``data`` (bytes, text as UTF-8, or a function writing to a binary file) all at
    once; on any failure the old file (or no file) stays and no temporary file is left."""
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_UMASK)  # mkstemp makes 0600; a report is as readable as any file
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise write_error(exc, path, what) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return path


def append_whole(fd: int, data: bytes, path: str | os.PathLike, what: str = "") -> None:
    """Append ``data`` to the open file ``fd`` and fsync it; on a failure cut the file back to its previous
    length (the previous content stays as it was, nothing half-written) and raise a ``WriteError``."""
    start = os.fstat(fd).st_size
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, start)
            os.fsync(fd)
        raise write_error(exc, path, what) from None


# Which files of a folder vla-bench wrote (report, compare, robustness outputs): ``--out`` never overwrites a file
# it did not write, e.g. someone's own report.md in the folder named.
OUTPUTS = ".vla-bench-outputs.json"
_LEGACY_JSON = ("report.json", "compare.json", "robustness.json")


def _listed(folder: Path) -> set[str]:
    try:
        data = json.loads((folder / OUTPUTS).read_text())
        return {str(x) for x in data.get("files", [])} if isinstance(data, dict) else set()
    except (OSError, ValueError):
        return set()


def _legacy_ours(folder: Path) -> bool:
    """A folder vla-bench wrote into before it kept ``OUTPUTS``: a run directory, or one holding its JSON."""
    if (folder / "manifest.json").is_file() and (folder / "episodes.jsonl").exists():
        return True
    for name in _LEGACY_JSON:
        try:
            doc = json.loads((folder / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and "schema_version" in doc and ("harness_version" in doc or "kind" in doc):
            return True
    return False


def output_folder(folder: str | os.PathLike, what: str) -> Path:
    """The folder a command writes its outputs into, created; a clear error when it cannot be."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise VlaBenchError(f"{what} output {folder} is a file, not a folder; pass --out FOLDER")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VlaBenchError(f"cannot create the {what} folder {folder}: {exc.strerror or exc}. "
                            "Pass --out FOLDER where you can write.") from None
    return folder


def write_outputs(folder: Path, files: dict[str, Data], what: str = "report", claim: tuple[str, ...] = ()) -> list[Path]:
    """Write ``files`` (name -> data) into ``folder``, each atomically, after checking that none of them (nor
    the names in ``claim``, written later by the caller) is a file vla-bench did not write; records them
    in ``OUTPUTS``."""
    folder = Path(folder)
    names = list(files) + [n for n in claim if n not in files]
    listed = _listed(folder)
    foreign = [n for n in names if (folder / n).exists() and n not in listed]
    if foreign and ((folder / OUTPUTS).exists() or not _legacy_ours(folder)):  # legacy: before OUTPUTS was kept
        raise VlaBenchError(f"refusing to overwrite {folder / foreign[0]}: vla-bench did not write it (no record "
                            f"in {folder / OUTPUTS}). Pass --out to another folder, or move the file away.")
    paths = [atomic_write(folder / name, data, f"the {what}") for name, data in files.items()]
    if not set(names) <= listed:
        atomic_write(folder / OUTPUTS, json.dumps({"written_by": "vla-bench", "files": sorted(listed | set(names))},
                                                  indent=1) + "\n", f"the {what}")
    return paths


__all__ = ["WriteError", "atomic_write", "append_whole", "write_error", "free_space", "output_folder",
           "write_outputs", "OUTPUTS", "read_json", "file_size"]


def file_size(path: Path) -> str:
    try:
        return f"{path.stat().st_size} bytes"
    except OSError:
        return "unreadable"


def read_json(path: Path, what: str = "checkpoint file") -> dict:
    """A JSON object file as a dict; a VlaBenchError naming the file (``what``) and what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise VlaBenchError(f"{what} {path} is missing")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise VlaBenchError(f"{what} {path} is damaged: not UTF-8 text (byte {exc.start}; {file_size(path)})") from None
    except ValueError as exc:
        where = f"line {exc.lineno}, column {exc.colno}: {exc.msg}" if hasattr(exc, "lineno") else str(exc)
        raise VlaBenchError(f"{what} {path} is damaged: not valid JSON ({where}; {file_size(path)}: truncated or "
                            "overwritten?). Copy it again.") from None
    except OSError as exc:
        raise VlaBenchError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise VlaBenchError(f"{what} {path} is damaged: a JSON {type(data).__name__}, not an object")
    return data
