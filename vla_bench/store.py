"""Run directories: a manifest and a crash-safe per-episode log.

Layout of ``results/<run-name>/``:
  manifest.json    what was run (suite, split, options, policy and its config, protocol fingerprint,
                   harness version and git commit, package versions, asset checksums); written atomically
  episodes.jsonl   one JSON line per finished episode attempt, appended and fsynced before the next one
  videos/          optional per-episode mp4

Why fsynced JSONL rather than SQLite: exactly one process (the run's driver) writes, every write is an
append of one small record, and the file stays greppable, diffable and trivially mergeable across cluster
shards. A crash (even ``kill -9``) can only leave a partial last line, which is detected and cut off on the
next open; every complete line was fsynced before the next episode was recorded. A lock file keeps two
drivers from writing to one run at once.
"""
from __future__ import annotations

import fcntl
import json
import os
import platform
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vla_bench import __version__
from vla_bench.types import SECRET_NAME, EpisodeResult, VlaBenchError, redact, to_jsonable

MANIFEST = "manifest.json"
EPISODES = "episodes.jsonl"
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


def build_manifest(suite, suite_ref: str, split: str, protocol, policy: str, policy_options: dict[str, Any],
                   episodes: list, selection: dict[str, Any], label: str | None = None) -> dict[str, Any]:
    """What a run records about itself before any episode runs (no simulator needed)."""
    manifest = {
        "suite": suite.name, "suite_ref": suite_ref, "split": split, "suite_options": suite.options(),
        "policy": policy, "policy_config": {"name": policy, "options": redact(policy_options)},
        "protocol": protocol.to_dict(), "protocol_fingerprint": protocol.fingerprint(),
        "deviations": list(protocol.deviations), "warnings": list(protocol.warnings),
        "asset_checksums": dict(protocol.asset_checksums),
        "seeds": {e.episode_id: e.seed for e in episodes[:2000]},
        "episodes_requested": len(episodes), "selection": selection,
        "packages": package_versions(tuple(suite.packages)), "sessions": [session_info()],
    }
    if label:
        manifest["label"] = label
    return manifest


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_results(path: Path) -> list[EpisodeResult]:
    """All complete records of a run (every attempt), in the order written; a torn last line is skipped."""
    out = []
    if not path.exists():
        return out
    with open(path, "rb") as f:
        for raw in f:
            if not raw.endswith(b"\n"):
                break  # torn write from a crash
            try:
                out.append(EpisodeResult.from_dict(json.loads(raw)))
            except (json.JSONDecodeError, TypeError):
                continue
    return out


def final_results(records: list[EpisodeResult]) -> list[EpisodeResult]:
    """The last attempt of each episode, in episode order."""
    last: dict[str, EpisodeResult] = {}
    for r in records:
        last[r.episode_id] = r
    return sorted(last.values(), key=lambda r: r.index)


@dataclass
class RunStore:
    root: Path
    manifest: dict[str, Any]

    @property
    def episodes_path(self) -> Path:
        return self.root / EPISODES

    @classmethod
    def open(cls, root: Path, manifest: dict[str, Any]) -> "RunStore":
        """Create the run directory, or reopen it for resuming after checking the config matches."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        store = cls(root, manifest)
        store._lock()
        mpath = root / MANIFEST
        if mpath.exists():
            old = json.loads(mpath.read_text())
            diffs = [k for k in CONFIG_KEYS if old.get(k) != manifest.get(k)]
            if diffs:
                lines = [f"  {k}: stored {old.get(k)!r}, now {manifest.get(k)!r}" for k in diffs]
                store._unlock()
                raise VlaBenchError(
                    f"refusing to resume {root}: it was started with a different configuration:\n"
                    + "\n".join(lines)
                    + "\nUse another --run-name (or delete the directory) to start a new run."
                )
            manifest = {**old, "sessions": old.get("sessions", []) + manifest.get("sessions", [])}
            store.manifest = manifest
        store._write_manifest()
        store._repair_tail()
        store._fh = open(store.episodes_path, "a")
        return store

    def _lock(self) -> None:
        self._lockf = open(self.root / ".lock", "w")
        try:
            fcntl.flock(self._lockf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise VlaBenchError(f"another vla-bench process is writing to {self.root}; wait for it or stop it")

    def _unlock(self) -> None:
        fcntl.flock(self._lockf, fcntl.LOCK_UN)
        self._lockf.close()

    def _repair_tail(self) -> None:
        p = self.episodes_path
        if not p.exists():
            return
        data = p.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(p, "r+b") as f:
                f.truncate(cut)
                os.fsync(f.fileno())

    def _write_manifest(self) -> None:
        _write_atomic(self.root / MANIFEST, json.dumps(to_jsonable(self.manifest), indent=2, sort_keys=True))

    def record_policy(self, built: dict[str, Any]) -> None:
        """Record the policy as a worker built it (options with defaults, cameras, image size). An image
        size the policy asks the env for changes pixels: it becomes a deviation of this run."""
        built = to_jsonable(built)
        if self.manifest.get("policy_built") == built:
            return
        self.manifest["policy_built"] = built
        size = built.get("image_size")
        if size is not None:
            dev = f"image_size={size}: the env resizes the official frames for this policy"
            devs = self.manifest.setdefault("deviations", [])
            if dev not in devs:
                devs.append(dev)
        self._write_manifest()

    def records(self) -> list[EpisodeResult]:
        return read_results(self.episodes_path)

    def append(self, result: EpisodeResult) -> None:
        self._fh.write(json.dumps(to_jsonable(result.to_dict())) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if getattr(self, "_fh", None):
            self._fh.close()
            self._fh = None
        if getattr(self, "_lockf", None):
            self._unlock()
            self._lockf = None


def load_run(root: Path) -> tuple[dict[str, Any], list[EpisodeResult]]:
    root = Path(root)
    mpath = root / MANIFEST
    if not mpath.exists():
        raise VlaBenchError(f"{root} is not a vla-bench run directory (no {MANIFEST})")
    return json.loads(mpath.read_text()), final_results(read_results(root / EPISODES))


def session_info() -> dict[str, Any]:
    import datetime

    return {"started": datetime.datetime.now().isoformat(timespec="seconds"), "argv": redact_argv(sys.argv),
            "harness_version": __version__, "git_commit": git_commit(), "host": platform.node()}


def redact_argv(argv: list[str]) -> list[str]:
    """The command line with secret option values (``--policy-arg api_key=...``, ``--token X``) masked."""
    out, hide_next = [], False
    for a in argv:
        if hide_next:
            out.append("<redacted>")
            hide_next = False
            continue
        key, sep, _ = a.partition("=")
        if sep and SECRET_NAME.search(key):
            out.append(f"{key}=<redacted>")
        elif a.startswith("--") and SECRET_NAME.search(a) and not sep:
            out.append(a)
            hide_next = True
        else:
            out.append(a)
    return out
