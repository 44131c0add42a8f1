"""Run directories: a manifest and a crash-safe per-episode log.

Layout of ``results/<run-name>/``:
  manifest.json    what was run (suite, split, options, policy and its config, protocol fingerprint,
                   harness version and git commit, package versions, asset checksums); written atomically;
                   read and written as a ``Manifest`` (``read_manifest``)
  episodes.jsonl   one JSON line per finished episode attempt, appended and fsynced before the next one
  videos/          optional per-episode mp4

Why fsynced JSONL rather than SQLite: exactly one process (the run's driver) writes, every write is an
append of one small record, and the file stays greppable, diffable and trivially mergeable across cluster
shards. A crash (even ``kill -9``) can only leave a partial last line, which is detected and cut off on the
next open; every complete line was fsynced before the next episode was recorded. A lock file keeps two
drivers from writing to one run at once.

Damaged files (a disk error, a bad copy, a hand edit) never give a traceback: a manifest that is not a JSON
object with the expected fields is refused with a message naming the file and position; an episodes line
that is not a valid record is named (file, line, reason) by ``load_run`` (the report) and, when the run is
resumed, moved to ``episodes.quarantine.jsonl`` (appended, with its line number and reason) so that its
episode runs again; every valid line is kept byte for byte.
"""
from __future__ import annotations

import base64
import datetime
import fcntl
import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from vla_bench import __version__
from vla_bench.fileio import WriteError, append_whole, atomic_write, write_error
from vla_bench.types import SECRET_OPTIONS, EpisodeResult, VlaBenchError, redact, to_jsonable

MANIFEST = "manifest.json"
EPISODES = "episodes.jsonl"
QUARANTINE = "episodes.quarantine.jsonl"
# Keys of the manifest that must match for a run to be resumed.
CONFIG_KEYS = ("suite", "split", "suite_options", "policy", "policy_config", "protocol_fingerprint")


def git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if out.returncode == 0:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return None


CORE_PACKAGES = ("numpy", "scipy", "pandas", "gymnasium", "torch", "transformers", "tokenizers")


def package_versions(names: tuple[str, ...] = (), missing: str | None = None) -> dict[str, str]:
    """Installed versions of the core packages and ``names`` (a suite's simulator packages); a package
    that is not installed is left out, or reported as ``missing`` when given."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in CORE_PACKAGES + tuple(names):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if missing is not None:
                out[name] = missing
    return out


@dataclass(kw_only=True)
class Manifest:
    """A run's ``manifest.json``, one field per key (``to_dict`` gives the file's keys and values). A field
    that is None is not in the file; keys this version does not know are kept in ``extra``."""

    suite: str
    suite_ref: str | None = None
    split: str
    suite_options: dict[str, Any] = field(default_factory=dict)
    policy: str
    policy_config: dict[str, Any] = field(default_factory=dict)
    protocol: dict[str, Any] = field(default_factory=dict)
    protocol_fingerprint: str | None = None
    deviations: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    asset_checksums: dict[str, str] = field(default_factory=dict)
    seeds: dict[str, Any] = field(default_factory=dict)
    episodes_requested: int | None = None
    selection: dict[str, Any] | None = None
    selections: list[dict[str, Any]] = field(default_factory=list)  # one per session (its selection)
    packages: dict[str, str] = field(default_factory=dict)
    sessions: list[dict[str, Any]] = field(default_factory=list)
    label: str | None = None
    label_auto: bool | None = None  # True: the harness chose the label (``runner.auto_label``)
    policy_built: dict[str, Any] | None = None  # the policy as a worker built it (``RunStore.record_policy``)
    early_stop: dict[str, Any] | None = None  # --stop-when's record (``stopping.finish``)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)
               if f.name != "extra" and getattr(self, f.name) is not None}
        return {**out, **{k: v for k, v in self.extra.items() if k not in out}}

    @classmethod
    def from_dict(cls, d: dict[str, Any], path: Path | str | None = None) -> "Manifest":
        """A manifest read from ``d``; VlaBenchError naming ``path`` and the field when a field is missing or
        of the wrong type. Fields older manifests lack get their defaults."""
        if not isinstance(d, dict):
            raise _damaged(path, f"it holds a JSON {_json_type(d)}, not an object")
        for key in _REQUIRED:
            if key not in d:
                raise _damaged(path, f"manifest has no {key!r} (written by a different vla-bench version?)")
        for key, types in _MANIFEST_TYPES.items():
            if key in d and not _typed(d[key], types):
                raise _damaged(path, f"field {key!r} must be a {' or '.join(_TYPE_NAMES[t] for t in types)}, "
                                     f"got {_short(d[key])}")
        for key in ("deviations", "warnings"):
            if not all(isinstance(x, str) for x in d.get(key, [])):
                raise _damaged(path, f"field {key!r} must be a list of strings")
        for key in ("sessions", "selections"):
            if not all(isinstance(x, dict) for x in d.get(key, [])):
                raise _damaged(path, f"field {key!r} must be a list of objects")
        if not isinstance(d.get("protocol", {}).get("warnings", []), list):
            raise _damaged(path, "field 'protocol.warnings' must be a list")
        known = {f.name for f in fields(cls)} - {"extra"}
        values = {k: v for k, v in d.items() if k in known and v is not None}
        return cls(**values, extra={k: v for k, v in d.items() if k not in known})


def build_manifest(suite, suite_ref: str, split: str, protocol, policy: str, policy_options: dict[str, Any],
                   episodes: list, selection: dict[str, Any], label: str | None = None,
                   secrets: frozenset[str] | tuple[str, ...] = SECRET_OPTIONS) -> Manifest:
    """What a run records about itself before any episode runs (no simulator needed). ``secrets``: the
    policy's secret option names (``types.secret_names``), recorded as ``<set>`` and masked in the command line."""
    return Manifest(
        suite=suite.name, suite_ref=suite_ref, split=split, suite_options=suite.options(),
        policy=policy, policy_config={"name": policy, "options": redact(policy_options, secrets)},
        protocol=protocol.to_dict(), protocol_fingerprint=protocol.fingerprint(),
        deviations=list(protocol.deviations), warnings=list(protocol.warnings),
        asset_checksums=dict(protocol.asset_checksums),
        seeds={e.episode_id: e.seed for e in episodes[:2000]},
        episodes_requested=len(episodes), selection=selection,
        selections=[{**selection, "session": 1, "episodes_selected": len(episodes)}],
        packages=package_versions(tuple(suite.packages)), sessions=[session_info(secrets)],
        label=label or None,
    )


def _write_atomic(path: Path, text: str) -> None:
    atomic_write(path, text)


def _write_atomic_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, data)


class BadRecord(ValueError):
    """An episodes line that is not a valid record; the message is the reason."""


_OPTIONAL = {  # field -> (accepted types, description); bool is not an int here
    "subtasks_completed": ((int,), "a non-negative integer"), "steps": ((int,), "a non-negative integer"),
    "wall_time": ((int, float), "a number"), "attempt": ((int,), "an integer >= 1"),
    "error": ((str, type(None)), "a string or null"), "video": ((str, type(None)), "a string or null"),
    "metrics": ((dict,), "an object"), "subtasks": ((list,), "a list"),
}


def _typed(value: Any, types: tuple[type, ...]) -> bool:
    return isinstance(value, types) and not (isinstance(value, bool) and bool not in types)


def parse_record(raw: bytes) -> EpisodeResult:
    """One episodes line (without its newline) as an EpisodeResult; BadRecord saying why it is not one."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadRecord(f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at column {exc.start + 1})") from None
    if not text.strip():
        raise BadRecord("an empty line" if not text else "a blank line")
    if "\x00" in text:
        raise BadRecord(f"NUL bytes at column {text.index(chr(0)) + 1}")
    try:
        d = json.loads(text)
    except ValueError as exc:
        raise BadRecord(f"not JSON ({getattr(exc, 'msg', exc)} at column {getattr(exc, 'colno', '?')})") from None
    except RecursionError:
        raise BadRecord("not JSON (nested too deeply)") from None
    if not isinstance(d, dict):
        raise BadRecord(f"a JSON {_json_type(d)}, not an episode record (an object)")
    for key, types, what in (("episode_id", (str,), "a non-empty string"), ("index", (int,), "a non-negative integer"),
                             ("task", (str,), "a string"), ("success", (bool,), "true or false")):
        if key not in d:
            raise BadRecord(f"field {key!r} is missing")
        if not _typed(d[key], types) or (key == "episode_id" and not d[key]) or (key == "index" and d[key] < 0):
            raise BadRecord(f"field {key!r} must be {what}, got {_short(d[key])}")
    for key, (types, what) in _OPTIONAL.items():
        if key in d and (not _typed(d[key], types) or (key in ("subtasks_completed", "steps") and d[key] < 0)
                         or (key == "attempt" and d[key] < 1)
                         or (key == "wall_time" and not math.isfinite(d[key]))):
            raise BadRecord(f"field {key!r} must be {what}, got {_short(d[key])}")
    for i, st in enumerate(d.get("subtasks", [])):
        if not (isinstance(st, dict) and _typed(st.get("name"), (str,)) and _typed(st.get("success"), (bool,))
                and _typed(st.get("steps"), (int,))):
            raise BadRecord(f"subtasks[{i}] must be an object with name, success and steps, got {_short(st)}")
    try:
        return EpisodeResult.from_dict(d)
    except (TypeError, ValueError) as exc:  # pragma: no cover - the checks above cover the fields
        raise BadRecord(f"not an episode record ({exc})") from None


def _json_type(v: Any) -> str:
    return {list: "list", str: "string", int: "number", float: "number", bool: "boolean",
            type(None): "null"}.get(type(v), type(v).__name__)


def _short(v: Any) -> str:
    text = json.dumps(v) if not isinstance(v, float) or math.isfinite(v) else str(v)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass
class BadLine:
    line: int  # 1-based
    reason: str
    raw: bytes


@dataclass
class Scan:
    """An episodes file read line by line: the valid records, the bad complete lines, a torn last line."""

    records: list[EpisodeResult] = field(default_factory=list)
    good: list[bytes] = field(default_factory=list)  # the valid lines as stored (with their newline)
    bad: list[BadLine] = field(default_factory=list)
    torn: bytes = b""  # bytes after the last newline (a write cut by a crash)


def scan_results(path: Path) -> Scan:
    scan = Scan()
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return scan
    except IsADirectoryError:
        raise VlaBenchError(f"{path} is a directory, not a results file") from None
    except OSError as exc:
        raise VlaBenchError(f"cannot read {path}: {exc.strerror or exc}") from None
    lines = data.split(b"\n")
    scan.torn = lines.pop()  # b"" when the file ends with a newline
    for n, raw in enumerate(lines, 1):
        try:
            scan.records.append(parse_record(raw))
            scan.good.append(raw + b"\n")
        except BadRecord as exc:
            scan.bad.append(BadLine(n, str(exc), raw))
    return scan


def read_results(path: Path) -> list[EpisodeResult]:
    """All valid records of a run (every attempt), in the order written; a torn last line and bad lines
    are skipped (``scan_results`` says which)."""
    return scan_results(path).records


def final_results(records: list[EpisodeResult]) -> list[EpisodeResult]:
    """The last attempt of each episode, in episode order."""
    last: dict[str, EpisodeResult] = {}
    for r in records:
        last[r.episode_id] = r
    return sorted(last.values(), key=lambda r: r.index)


@dataclass
class RunStore:
    root: Path
    manifest: Manifest

    @property
    def episodes_path(self) -> Path:
        return self.root / EPISODES

    @classmethod
    def open(cls, root: Path, manifest: Manifest | dict[str, Any]) -> "RunStore":
        """Create the run directory, or reopen it for resuming after checking the config matches."""
        root = Path(root)
        if isinstance(manifest, dict):
            manifest = Manifest.from_dict(manifest)
        _make_run_dir(root)
        store = cls(root, manifest)
        store._lock()
        try:
            store._remove_stale_temp_files()
            store._resume_manifest()
            store._write_manifest()
            store._quarantine()
            try:
                store._fd = os.open(store.episodes_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            except OSError as exc:
                raise write_error(exc, store.episodes_path) from None
        except BaseException:
            store._unlock()
            store._lockf = None
            raise
        return store

    def _resume_manifest(self) -> None:
        root, manifest = self.root, self.manifest
        mpath = root / MANIFEST
        if not mpath.exists():
            return
        old = read_manifest(mpath)
        diffs = [k for k in CONFIG_KEYS if getattr(old, k) != getattr(manifest, k)]
        if diffs:
            lines = [f"  {k}: stored {getattr(old, k)!r}, now {getattr(manifest, k)!r}" for k in diffs]
            raise VlaBenchError(
                f"refusing to resume {root}: it was started with a different configuration:\n"
                + "\n".join(lines)
                + "\nUse another --run-name (or delete the directory) to start a new run."
            )
        new_label = manifest.label
        if manifest.label_auto:  # the harness's own label (e.g. udvla-random-tiny) never overrides one
            new_label = None
            if not old.label:
                old.label, old.label_auto = manifest.label, True
        if new_label is not None and new_label != old.label:
            was = f"--label {old.label!r}" if old.label else "no --label (its rows are named by the policy)"
            raise VlaBenchError(
                f"refusing to resume {root} with --label {new_label!r}: it was made with {was}, and a run has "
                "one label for all its episodes. Resume without --label (or with the same one), or use another "
                "--run-name for a run under the new label."
            )
        sessions = old.sessions + manifest.sessions
        selections = list(old.selections)
        if not selections and old.selection is not None:  # a run made before selections were kept
            selections = [{**old.selection, "session": 1, "episodes_selected": old.episodes_requested}]
        for sel in manifest.selections:
            selections.append({**sel, "session": len(sessions)})
        old.sessions, old.selections = sessions, selections
        if manifest.selection is not None:
            old.selection = manifest.selection
        seeds = dict(old.seeds)
        for k, v in manifest.seeds.items():
            if len(seeds) >= 2000:
                break
            seeds.setdefault(k, v)
        old.seeds = seeds
        if old.episodes_requested is None:
            old.episodes_requested = manifest.episodes_requested
        if not old.warnings:
            old.warnings = list(manifest.warnings)
        self.manifest = old

    def set_coverage(self, covered: int, note: str | None) -> None:
        """What the run's episodes cover after this session's selection: ``episodes_requested`` and the note
        the report prints when sessions selected different episodes (``note`` None: no note)."""
        self.manifest.episodes_requested = covered
        warnings = [w for w in self.manifest.warnings if not w.startswith(COVERAGE_NOTE)]
        if note:
            warnings.append(note)
        self.manifest.warnings = warnings
        self._write_manifest()

    def add_warning(self, text: str) -> None:
        warnings = self.manifest.warnings
        if text not in warnings:
            warnings.append(text)
            self._write_manifest()

    def _lock(self) -> None:
        try:
            self._lockf = open(self.root / ".lock", "a")
        except OSError as exc:
            raise VlaBenchError(f"cannot write to the run directory {self.root}: {exc.strerror or exc}. "
                                "Pass --results-dir FOLDER where you can write (or copy the run there "
                                "to resume it).") from None
        try:
            fcntl.flock(self._lockf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise VlaBenchError(f"another vla-bench process is writing to {self.root}; wait for it or stop it")

    def _remove_stale_temp_files(self) -> None:
        """Temporary files a killed writer left (``fileio.atomic_write``'s, and older versions' ``X.tmp``): safe
        to remove while this process holds the lock, as no other writer can be using them."""
        for p in [*self.root.glob(".*.tmp"), self.root / f"{MANIFEST}.tmp", self.root / f"{EPISODES}.tmp"]:
            try:
                if p.is_file():
                    p.unlink()
            except OSError:
                pass

    def _unlock(self) -> None:
        fcntl.flock(self._lockf, fcntl.LOCK_UN)
        self._lockf.close()

    def _quarantine(self) -> None:
        """Move bad lines and a torn last line to the quarantine file (their episodes then run again);
        keep every valid line byte for byte."""
        p = self.episodes_path
        if p.is_dir():
            raise VlaBenchError(f"{p} is a directory; a run keeps its results in that file. Move it away.")
        scan = scan_results(p)
        if not scan.bad and not scan.torn:
            return
        now = datetime.datetime.now().isoformat(timespec="seconds")
        session = len(self.manifest.sessions)
        entries = [(b.line, b.reason, b.raw) for b in scan.bad]
        if scan.torn:
            entries.append((len(scan.good) + len(scan.bad) + 1, "incomplete last line (a write cut by a crash)",
                            scan.torn))
        qpath = self.root / QUARANTINE
        text = "".join(json.dumps({"line": line, "reason": reason, "quarantined": now, "session": session,
                                   "text": raw.decode("utf-8", "backslashreplace")[:500],
                                   "raw_base64": base64.b64encode(raw).decode()}) + "\n"
                       for line, reason, raw in entries)
        try:
            fd = os.open(qpath, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        except OSError as exc:
            raise write_error(exc, qpath) from None
        try:
            append_whole(fd, text.encode(), qpath)
        finally:
            os.close(fd)
        _write_atomic_bytes(p, b"".join(scan.good))
        for b in scan.bad:
            print(f"vla-bench: warning: {p} line {b.line}: {b.reason}; moved to {QUARANTINE} (the episode it "
                  "recorded runs again)", file=sys.stderr)

    def _write_manifest(self) -> None:
        _write_atomic(self.root / MANIFEST, json.dumps(to_jsonable(self.manifest.to_dict()), indent=2, sort_keys=True))

    def record_policy(self, built: dict[str, Any]) -> None:
        """Record the policy as a worker built it (options with defaults, cameras, image size). An image
        size the policy asks the env for changes pixels: it becomes a deviation of this run."""
        built = to_jsonable(built)
        if self.manifest.policy_built == built:
            return
        self.manifest.policy_built = built
        size = built.get("image_size")
        if size is not None:
            dev = f"image_size={size}: the env resizes the official frames for this policy"
            devs = self.manifest.deviations
            if dev not in devs:
                devs.append(dev)
        self._write_manifest()

    def records(self) -> list[EpisodeResult]:
        return read_results(self.episodes_path)

    def append(self, result: EpisodeResult) -> None:
        """One line, fsynced; a failed write (a full disk) leaves the file as it was before (no torn line)."""
        line = (json.dumps(to_jsonable(result.to_dict())) + "\n").encode()
        try:
            append_whole(self._fd, line, self.episodes_path, "the run's results")
        except WriteError as exc:
            raise WriteError(f"{exc}. Every episode recorded before is saved; rerun the same command once there "
                             "is space (or resume a copy of the run folder elsewhere) and the run goes on",
                             exc.errno, exc.filename) from None

    def close(self) -> None:
        """Never raises: everything recorded was fsynced by ``append``."""
        if getattr(self, "_fd", None) is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None
        if getattr(self, "_lockf", None):
            try:
                self._unlock()
            except OSError:
                pass
            self._lockf = None


def _make_run_dir(root: Path) -> None:
    for parent in (root, *root.parents):
        if parent.exists():
            if not parent.is_dir():
                what = "the run directory" if parent == root else "a folder on the way to the run directory"
                raise VlaBenchError(f"cannot use {root} for the run: {parent} ({what}) is a file, not a folder. "
                                    "Pass --results-dir FOLDER (or another --run-name).")
            break
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VlaBenchError(f"cannot create the run directory {root}: {exc.strerror or exc}. "
                            "Pass --results-dir FOLDER where you can write.") from None


COVERAGE_NOTE = "selections differ: "
# Manifest fields whose type the harness relies on (checked on every read; others are kept as they are).
_MANIFEST_TYPES = {
    "suite": (str,), "split": (str,), "policy": (str,), "suite_ref": (str,), "label": (str, type(None)),
    "suite_options": (dict,), "policy_config": (dict,), "protocol": (dict,), "protocol_fingerprint": (str,),
    "deviations": (list,), "warnings": (list,), "asset_checksums": (dict,), "seeds": (dict,),
    "episodes_requested": (int, type(None)), "selection": (dict, type(None)), "selections": (list,),
    "sessions": (list,), "packages": (dict,), "policy_built": (dict,),
}
_REQUIRED = ("suite", "split", "policy")


def _damaged(path: Path | str | None, what: str) -> VlaBenchError:
    path = Path(path) if path is not None else None
    episodes = f"the episodes in {path.with_name(EPISODES)}" if path is not None else "the run's episodes"
    return VlaBenchError(
        f"{path or 'the manifest'} is damaged: {what}. It records what the run is (suite, split, policy, protocol), "
        f"so the run cannot be resumed or reported without it. Fix: restore it (from a backup, or the copy it came "
        f"from); {episodes} are kept. Or start again under another --run-name."
    )


def read_manifest(path: Path) -> Manifest:
    """The manifest of a run, checked: a VlaBenchError naming the file and the problem when damaged."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise _damaged(path, "it is a directory") from None
    except OSError as exc:
        raise VlaBenchError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not raw.strip():
        raise _damaged(path, "it is empty")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _damaged(path, f"not UTF-8 text (byte {exc.start})") from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        where = f"line {exc.lineno}, column {exc.colno}: {exc.msg}" if hasattr(exc, "lineno") else str(exc)
        raise _damaged(path, f"not valid JSON ({where})") from None
    except RecursionError:
        raise _damaged(path, "not valid JSON (nested too deeply)") from None
    return Manifest.from_dict(data, path)


_TYPE_NAMES = {str: "string", dict: "object", list: "list", int: "integer", type(None): "null"}


def load_run(root: Path) -> tuple[Manifest, list[EpisodeResult]]:
    """A run's manifest and final results, for reports. Damaged files: a VlaBenchError naming file and line."""
    root = Path(root)
    if not root.exists():
        raise VlaBenchError(f"run directory {root} does not exist")
    if not root.is_dir():
        raise VlaBenchError(f"{root} is a file, not a run directory")
    mpath = root / MANIFEST
    if not mpath.exists():
        raise VlaBenchError(f"{root} is not a vla-bench run directory (no {MANIFEST})")
    manifest = read_manifest(mpath)
    scan = scan_results(root / EPISODES)
    if scan.bad:
        listed = "\n".join(f"  {root / EPISODES} line {b.line}: {b.reason}" for b in scan.bad[:5])
        more = f"\n  ... and {len(scan.bad) - 5} more" if len(scan.bad) > 5 else ""
        raise VlaBenchError(
            f"{len(scan.bad)} damaged line(s) in {root / EPISODES}:\n{listed}{more}\n"
            f"A report would silently leave their episodes out. Fix: rerun the run's eval command (see "
            f"'sessions' in {mpath}): it moves them to {QUARANTINE} and runs their episodes again."
        )
    return manifest, final_results(scan.records)


def session_info(secrets: frozenset[str] | tuple[str, ...] = SECRET_OPTIONS) -> dict[str, Any]:
    return {"started": datetime.datetime.now().isoformat(timespec="seconds"), "argv": redact_argv(sys.argv, secrets),
            "harness_version": __version__, "git_commit": git_commit(), "host": platform.node()}


def redact_argv(argv: list[str], secrets: frozenset[str] | tuple[str, ...] = SECRET_OPTIONS) -> list[str]:
    """The command line with the values of secret options (``secrets``: names, as in ``--policy-arg
    api_key=...``, ``--api-key X``, ``--token=X``) masked."""
    names = set(secrets)

    def secret(key: str) -> bool:
        return key.lstrip("-").replace("-", "_") in names

    out, hide_next = [], False
    for a in argv:
        if hide_next:
            out.append("<redacted>")
            hide_next = False
            continue
        key, sep, _ = a.partition("=")
        if sep and secret(key):
            out.append(f"{key}=<redacted>")
        elif a.startswith("--") and not sep and secret(a):
            out.append(a)
            hide_next = True
        else:
            out.append(a)
    return out
