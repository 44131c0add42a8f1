"""The `evaluate` driver: select the official episodes, open (or resume) the run, hand the episodes to a
backend, record every attempt, show progress.

The episode loop is in ``episode.py``, the worker pools in ``backends.py``, the manifest and results store
in ``store.py``. The driver is the only writer of the run's results, so resuming never duplicates an
episode, whatever backend ran it.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field, fields
from typing import NamedTuple
from pathlib import Path
from typing import Any, Iterable

from vla_bench import registry, stopping
from vla_bench.backends import Backend, make_backend
from vla_bench.episode import INFRA_ERRORS, Job, retryable
from vla_bench.store import Manifest
from vla_bench.suite import check_split
from vla_bench.types import EpisodeResult, EpisodeSpec, ErrorKind, VlaBenchError


@dataclass(kw_only=True)
class Selection:
    """Which episodes of which suite: the part of a command that eval, record and ablate share (one definition,
    one set of CLI flags, ``add_selection_arguments``). A selection is a subset of the split's official
    episodes, in their official order, with their ids and seeds; it never changes the protocol."""

    suite: str
    split: str | None = None
    suite_options: dict[str, Any] = field(default_factory=dict)
    episodes: int | None = None
    episodes_per_task: int | None = None
    tasks: list[str] | None = None
    episode_range: str | None = None           # "A:B": official indices A..B-1 of the split
    episode_range_per_task: str | None = None  # "A:B": positions A..B-1 within each task (LIBERO init states)
    episode_ids: list[str] | None = None       # these episode ids (official order kept)

    def selection(self) -> dict[str, Any]:
        """This object's selection fields, e.g. to build an ``EvalConfig`` from a ``RecordConfig``."""
        return {f.name: getattr(self, f.name) for f in fields(Selection)}


def selection_from_args(args) -> dict[str, Any]:
    """The ``Selection`` fields from the flags ``add_selection_arguments`` defines."""
    from vla_bench.registry import parse_options

    return dict(suite=args.suite, split=args.split, suite_options=parse_options(args.suite_arg, "--suite-arg"),
                episodes=args.episodes, episodes_per_task=args.episodes_per_task, tasks=args.tasks,
                episode_range=args.episode_range, episode_range_per_task=args.episode_range_per_task,
                episode_ids=args.episode_ids)


def add_selection_arguments(p) -> None:
    """The selection flags of ``eval`` and ``record`` (``Selection``, ``select_episodes``)."""
    p.add_argument("--suite", required=True, help="suite name (see `vla-bench list`) or module:Class")
    p.add_argument("--split", help="split (default: the suite's default)")
    p.add_argument("--suite-arg", action="append", default=[], metavar="KEY=VALUE", help="suite option")
    p.add_argument("--episodes", type=int, help="the first N episodes of the selection (official order)")
    p.add_argument("--episodes-per-task", type=int, help="the first N episodes of every task")
    p.add_argument("--task", action="append", dest="tasks",
                   help="restrict to this task: its name, or its id in the split's task list (repeatable)")
    p.add_argument("--episode-range", metavar="START:STOP",
                   help="episodes whose official index is in START..STOP-1 (e.g. CALVIN sequences 500:600)")
    p.add_argument("--episode-range-per-task", metavar="START:STOP",
                   help="episodes at positions START..STOP-1 within each task's official episodes (e.g. LIBERO "
                        "init states 10:50 of every task)")
    p.add_argument("--episode-ids", action="append", metavar="ID[,ID...]|@FILE",
                   help="only these episode ids (as `vla-bench list SUITE --episodes` prints them); repeatable, "
                        "@FILE reads one id per line")


@dataclass(kw_only=True)
class EvalConfig(Selection):
    policy: str
    policy_options: dict[str, Any] = field(default_factory=dict)
    allow_train_episodes: bool = False         # evaluate episodes the policy was trained on (a deviation)
    workers: int = 1
    backend: str = "local"
    run_name: str | None = None
    results_dir: str = "results"
    video: bool = False
    retry_errors: bool = False
    episode_timeout: float | None = None
    progress: bool = True
    label: str | None = None
    policy_workers: int = 0      # 0: every env worker builds its own policy; N: N policy services
    max_batch: int = 8
    max_wait_ms: float = 20.0
    policy_python: str | None = None  # the policy services' interpreter (its own venv); None: this one
    device: str | None = None    # passed to the policy as its ``device`` option
    ray_address: str | None = None
    image_size: int | None = None  # env image size (None: the policy's, else the protocol's)
    observers: tuple[tuple[str, dict[str, Any]], ...] = ()  # ("module:Factory", kwargs), built in each worker
    stop_when: tuple[str, ...] = ()  # --stop-when rules (vla_bench.stopping): stop when any holds

    def __post_init__(self) -> None:
        if self.policy_workers < 0:
            raise VlaBenchError(f"--policy-workers must be >= 0, got {self.policy_workers}")
        if self.workers < 0:
            raise VlaBenchError(f"--workers must be >= 0 (0 = run in this process), got {self.workers}")
        if self.episode_timeout is not None and not (0 < self.episode_timeout < float("inf")):
            raise VlaBenchError(f"--episode-timeout must be a positive number of seconds, got {self.episode_timeout:g}")
        if self.max_batch < 1 or not self.max_wait_ms >= 0:
            raise VlaBenchError(f"--max-batch must be >= 1 and --max-wait-ms >= 0, got {self.max_batch} and "
                                f"{self.max_wait_ms:g}")
        if self.device is not None:
            self.policy_options = {**self.policy_options, "device": self.device}
        if self.policy_python is not None:
            if self.policy_workers < 1 or self.backend != "local":
                raise VlaBenchError("--policy-python needs --policy-workers N (>= 1) on the local backend")
            from vla_bench.service import check_interpreter

            self.policy_python = os.path.abspath(self.policy_python)  # not resolved: a venv's python is a link
            check_interpreter(self.policy_python)  # before any episode: a one-line error if it cannot serve


def task_names(suite, split: str, tasks: Iterable[str]) -> list[str]:
    """``--task`` values as task names: each is a name, or an id (its index in the split's official task
    list, as LIBERO numbers its tasks)."""
    names = list(suite.tasks(split))
    out, unknown = [], []
    for t in tasks:
        if t in names:
            out.append(t)
        elif t.isdigit() and int(t) < len(names):
            out.append(names[int(t)])
        else:
            unknown.append(t)
    if unknown:
        listing = ", ".join(f"{i} {n}" for i, n in enumerate(names))
        raise VlaBenchError(f"unknown task(s) {', '.join(unknown)} in {suite.name}/{split} (give a name or an id "
                            f"0..{len(names) - 1}); known tasks: {listing}")
    return out


def parse_range(text: Any, flag: str = "--episode-range") -> tuple[int, int | None]:
    """``"A:B"`` (B excluded, as a Python slice), ``"A:"`` (to the end) or ``(A, B)`` as (A, B or None)."""
    if isinstance(text, (list, tuple)) and len(text) == 2:
        a, b = text
    else:
        a, sep, b = str(text).partition(":")
        if not sep:
            raise VlaBenchError(f"{flag} {text!r}: write it as START:STOP (STOP excluded, e.g. 10:50) or START:")
    try:
        a = int(a)
        b = None if b in (None, "") else int(b)
    except (TypeError, ValueError):
        raise VlaBenchError(f"{flag} {text!r}: START and STOP must be whole numbers (e.g. 10:50)") from None
    if a < 0 or (b is not None and b <= a):
        raise VlaBenchError(f"{flag} {text!r}: needs 0 <= START < STOP")
    return a, b


def episode_id_list(items: Iterable[str] | None) -> list[str] | None:
    """``--episode-ids`` values as one list: each is an id, a comma-separated list of ids, or ``@FILE`` (one id
    per line, ``#`` comments)."""
    if not items:
        return None
    out: list[str] = []
    for item in items:
        if str(item).startswith("@"):
            path = Path(str(item)[1:])
            try:
                lines = path.read_text().splitlines()
            except OSError as exc:
                raise VlaBenchError(f"--episode-ids {item}: cannot read {path}: {exc.strerror or exc}") from None
            out += [x.split("#", 1)[0].strip() for x in lines if x.split("#", 1)[0].strip()]
        else:
            out += [x.strip() for x in str(item).split(",") if x.strip()]
    return list(dict.fromkeys(out))


def select_episodes(suite, split: str, episodes: int | None = None, episodes_per_task: int | None = None,
                    tasks: Iterable[str] | None = None, episode_range: Any = None,
                    episode_range_per_task: Any = None, episode_ids: Iterable[str] | None = None
                    ) -> list[EpisodeSpec]:
    """The official episode list of a split, narrowed to tasks, to the listed ids, to a range of official indices,
    to a range of positions within each task, then the first N per task, then the first N. The order is always
    the official one and the episodes keep their ids and seeds (a selection is a subset, not a new protocol)."""
    eps = suite.episodes(split)
    if tasks:
        wanted = set(task_names(suite, split, tasks))
        eps = [e for e in eps if e.task in wanted]
    if episode_ids:
        wanted_ids = list(episode_ids)
        known = {e.episode_id for e in suite.episodes(split)}
        unknown = [i for i in wanted_ids if i not in known]
        if unknown:
            raise VlaBenchError(f"--episode-ids: {len(unknown)} unknown id(s) in {suite.name}/{split}: "
                                f"{', '.join(unknown[:5])}{' ...' if len(unknown) > 5 else ''} (`vla-bench list "
                                f"{suite.name} --split {split} --episodes` lists them)")
        keep_ids = set(wanted_ids)
        eps = [e for e in eps if e.episode_id in keep_ids]
    if episode_range is not None:
        a, b = parse_range(episode_range)
        eps = [e for e in eps if e.index >= a and (b is None or e.index < b)]
    if episode_range_per_task is not None:
        a, b = parse_range(episode_range_per_task, "--episode-range-per-task")
        pos: dict[str, int] = {}
        within = {}
        for e in suite.episodes(split):  # the position of each episode within its task's official episodes
            within[e.episode_id] = pos.get(e.task, 0)
            pos[e.task] = within[e.episode_id] + 1
        eps = [e for e in eps if within[e.episode_id] >= a and (b is None or within[e.episode_id] < b)]
    if (episode_ids or episode_range is not None or episode_range_per_task is not None) and not eps:
        raise VlaBenchError("the episode selection holds no episode of " f"{suite.name}/{split} (`vla-bench list "
                            f"{suite.name} --split {split} --episodes` lists them with their indices)")
    if episodes_per_task is not None:
        if episodes_per_task < 1:
            raise VlaBenchError(f"--episodes-per-task must be >= 1, got {episodes_per_task}")
        seen: dict[str, int] = {}
        keep = []
        for e in eps:
            if seen.get(e.task, 0) < episodes_per_task:
                keep.append(e)
                seen[e.task] = seen.get(e.task, 0) + 1
        eps = keep
    if episodes is not None:
        if episodes < 1:
            raise VlaBenchError(f"--episodes must be >= 1, got {episodes}")
        eps = eps[:episodes]
    return eps


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text).strip("-")


def check_run_name(name: str) -> str:
    """A ``--run-name`` is one folder inside ``--results-dir``: one path component of printable characters."""
    why = None
    if not name.strip():
        why = "it is empty"
    elif name in (".", ".."):
        why = f"{name!r} is not a folder of its own"
    elif "/" in name or "\\" in name or os.sep in name or (os.altsep and os.altsep in name):
        why = "it contains a path separator"
    elif not name.isprintable():
        bad = next(c for c in name if not c.isprintable())
        why = f"it contains the non-printable character {bad!r}"
    elif len(name.encode()) > 200:
        why = "it is longer than 200 bytes"
    if why:
        raise VlaBenchError(f"bad --run-name {name!r}: {why}. A run name is one folder name inside --results-dir "
                            "(printable characters, no '/'; not '.' or '..'); pass --results-dir to put runs "
                            "elsewhere")
    return name


def selected(sel: Selection) -> tuple[Any, str, list[EpisodeSpec], tuple]:
    """(suite object, split, the selected episodes in official order, (range, range per task, ids) as the
    manifest records them) of a ``Selection``; cheap, no simulator."""
    suite = registry.make_suite(sel.suite, **sel.suite_options)
    split = check_split(suite, sel.split)
    episode_ids = episode_id_list(sel.episode_ids)
    rng = None if sel.episode_range is None else "%d:%s" % _range_text(sel.episode_range)
    rng_task = (None if sel.episode_range_per_task is None
                else "%d:%s" % _range_text(sel.episode_range_per_task, "--episode-range-per-task"))
    episodes = select_episodes(suite, split, sel.episodes, sel.episodes_per_task, sel.tasks, rng, rng_task,
                               episode_ids)
    return suite, split, episodes, (rng, rng_task, episode_ids)


class Prepared(NamedTuple):
    """What ``prepare`` resolved: the suite object, split, the selected episodes, the protocol, the manifest to
    write and the run folder."""

    suite: Any
    split: str
    episodes: list[EpisodeSpec]
    protocol: Any
    manifest: Manifest
    run_dir: Path


def prepare(cfg: EvalConfig) -> Prepared:
    """Validate the config and build the manifest without running anything (cheap, no simulator)."""
    from vla_bench.store import build_manifest

    suite, split, episodes, (rng, rng_task, episode_ids) = selected(cfg)
    if cfg.episodes is not None and cfg.episodes > len(episodes):
        what = "the selected tasks have" if cfg.tasks or cfg.episodes_per_task else "the split has"
        print(f"vla-bench: note: --episodes {cfg.episodes}: {what} {len(episodes)} episodes; evaluating all "
              f"{len(episodes)}", file=sys.stderr)
    protocol = suite.protocol(split)
    registry.check_options("policy", cfg.policy, cfg.policy_options)
    secrets = registry.secret_options("policy", cfg.policy)
    label, auto_warning = cfg.label, None
    auto = auto_label(cfg.policy, cfg.policy_options)
    if auto is not None:  # e.g. udvla without a checkpoint: a tiny random model, never taken for the paper's
        label = cfg.label or auto[0]
        auto_warning = f"{label}: {auto[1]}"
        print(f"vla-bench: warning: {auto[1]}; its rows are labelled {label!r}", file=sys.stderr)
    manifest = build_manifest(suite, cfg.suite, split, protocol, cfg.policy, cfg.policy_options, episodes,
                              selection={"episodes": cfg.episodes, "episodes_per_task": cfg.episodes_per_task,
                                         # names, not ids: sessions given either are the same selection
                                         "tasks": task_names(suite, split, cfg.tasks) if cfg.tasks else cfg.tasks,
                                         **{k: v for k, v in (("episode_range", rng),
                                                              ("episode_range_per_task", rng_task),
                                                              ("episode_ids", episode_ids)) if v is not None}},
                              label=label, secrets=secrets)
    trained = training_overlap(cfg.policy, cfg.policy_options, suite.name, split, episodes)
    if trained is not None and trained[0] and not cfg.allow_train_episodes:
        raise VlaBenchError(_overlap_refusal(trained, len(episodes)))
    if auto_warning:
        manifest.warnings = [*manifest.warnings, auto_warning]
        if not cfg.label:
            manifest.label_auto = True
    name = check_run_name(cfg.run_name) if cfg.run_name is not None else _slug(f"{suite.name}-{split}-{cfg.policy}")
    return Prepared(suite, split, episodes, protocol, manifest, Path(cfg.results_dir) / name)


def _range_text(value: Any, flag: str = "--episode-range") -> tuple[int, str]:
    a, b = parse_range(value, flag)
    return a, "" if b is None else str(b)


# --------------------------------------------------------------------------------- training data vs evaluation

TRAIN_OVERLAP = "in the training data: "  # the deviation an allowed overlap adds to the manifest starts so


def auto_label(policy: str, options: dict[str, Any]) -> tuple[str, str] | None:
    """(label, why) when these options make the policy something a reader must not mistake for the model it
    is named after, as its factory declares it: an optional ``auto_label(options)`` classmethod. The run's
    rows get that label (unless ``--label`` names one) and the reason is printed under every table."""
    hook = getattr(registry.resolve("policy", policy), "auto_label", None)
    return hook(dict(options)) if callable(hook) else None


def training_episodes(policy: str, options: dict[str, Any]) -> dict[str, Any] | None:
    """The episodes a policy was trained on, as its factory declares them without building the model: an
    optional ``training_episodes(**options)`` (a classmethod or staticmethod) returning ``None`` or a dict with
    ``suite``, ``split``, ``episode_ids`` and optionally ``protocol_fingerprint`` and ``dataset`` (what
    ``vla-bench record`` writes into a dataset's meta/info.json and a trained checkpoint keeps)."""
    import inspect

    hook = getattr(registry.resolve("policy", policy), "training_episodes", None)
    if not callable(hook):
        return None
    try:
        params = inspect.signature(hook).parameters.values()
        if not any(q.kind is q.VAR_KEYWORD for q in params):  # pass the options it names
            options = {k: v for k, v in options.items() if k in {q.name for q in params}}
    except (TypeError, ValueError):
        pass
    try:
        info = hook(**options)
    except VlaBenchError:
        raise
    except Exception as exc:
        raise VlaBenchError(f"policy {policy!r}: training_episodes() failed: {type(exc).__name__}: {exc}") from None
    if info is None:
        return None
    if not isinstance(info, dict) or not isinstance(info.get("episode_ids"), (list, tuple)):
        raise VlaBenchError(f"policy {policy!r}: training_episodes() must return None or a dict with a list "
                            f"'episode_ids', got {type(info).__name__}")
    return info


def training_overlap(policy: str, options: dict[str, Any], suite: str, split: str,
                     episodes: list[EpisodeSpec]) -> tuple[int, list[str], dict[str, Any]] | None:
    """(how many, which) of ``episodes`` are in the policy's training data, and its description; None when the
    policy declares none. Two episodes are the same when their suite, split and episode id are."""
    info = training_episodes(policy, options)
    if info is None:
        return None
    if info.get("suite") not in (None, suite) or info.get("split") not in (None, split):
        return 0, [], info
    seen = set(map(str, info["episode_ids"]))
    hit = [e.episode_id for e in episodes if e.episode_id in seen]
    return len(hit), hit, info


def _training_source(info: dict[str, Any]) -> str:
    what = f"dataset {info['dataset']}" if info.get("dataset") else "its training data"
    return (f"{what} ({info.get('suite')}/{info.get('split')}, {len(info['episode_ids'])} episodes, protocol "
            f"fingerprint {info.get('protocol_fingerprint') or '?'})")


def _overlap_refusal(trained: tuple[int, list[str], dict[str, Any]], total: int) -> str:
    n, hit, info = trained
    some = ", ".join(hit[:6]) + (" ..." if len(hit) > 6 else "")
    return (f"{n} of the {total} selected episodes are in the policy's training data, {_training_source(info)}: "
            f"{some}. Evaluate held-out episodes (--episode-range, --episode-range-per-task, --episode-ids), or "
            "pass --allow-train-episodes to evaluate them anyway (a deviation printed under every table).")


def _record_training_overlap(store, cfg: EvalConfig, suite, split: str, episodes: list[EpisodeSpec]) -> None:
    """An allowed overlap is a deviation of the run: how many of its episodes (this session's selection and
    those it already holds) were in the training data."""
    devs = [d for d in store.manifest.deviations if not d.startswith(TRAIN_OVERLAP)]
    covered = {e.episode_id: e for e in episodes}
    held = {r.episode_id for r in store.records()} - set(covered)
    if held:
        covered.update({e.episode_id: e for e in suite.episodes(split) if e.episode_id in held})
    trained = training_overlap(cfg.policy, cfg.policy_options, suite.name, split, list(covered.values()))
    if trained is not None and trained[0]:
        devs.append(f"{TRAIN_OVERLAP}{trained[0]} of {len(covered)} evaluated episodes were in the training data "
                    f"of the policy, {_training_source(trained[2])} (--allow-train-episodes)")
    if devs != store.manifest.deviations:
        store.manifest.deviations = devs
        store._write_manifest()


_SELECTION_KEYS = ("episodes", "episodes_per_task", "tasks", "episode_range", "episode_range_per_task",
                   "episode_ids")


def _describe_selection(sel: dict[str, Any]) -> str:
    parts = [f"--episodes {sel['episodes']}"] if sel.get("episodes") is not None else []
    if sel.get("episodes_per_task") is not None:
        parts.append(f"--episodes-per-task {sel['episodes_per_task']}")
    parts += [f"--task {t}" for t in sel.get("tasks") or []]
    for key in ("episode_range", "episode_range_per_task"):
        if sel.get(key) is not None:
            parts.append(f"--{key.replace('_', '-')} {sel[key]}")
    if sel.get("episode_ids"):
        ids = sel["episode_ids"]
        parts.append(f"--episode-ids {','.join(ids[:4])}{',...' if len(ids) > 4 else ''} ({len(ids)} ids)")
    return " ".join(parts) or "all episodes"


def _record_coverage(store, suite, split: str, episodes: list[EpisodeSpec]) -> None:
    """Record how many episodes the run covers over all its sessions' selections (``episodes_requested``)
    and, when the selections differ, a note for the report naming them."""
    from vla_bench.store import COVERAGE_NOTE

    selections = store.manifest.selections
    ids = {e.episode_id for e in episodes}
    groups: dict[str, list] = {}
    for sel in selections:
        groups.setdefault(_describe_selection(sel), []).append(sel.get("session", "?"))
    for sel in selections[:-1]:
        try:
            ids |= {e.episode_id for e in select_episodes(suite, split, *(sel.get(k) for k in _SELECTION_KEYS))}
        except (VlaBenchError, TypeError):
            pass  # a selection this suite no longer accepts: what it ran is in the results
    note = None
    if len(groups) > 1:
        note = (f"{COVERAGE_NOTE}{store.root.name} covers {len(ids)} episodes, the union of its sessions' "
                "selections: " + "; ".join(f"{d} (session{'s' if len(v) > 1 else ''} {', '.join(map(str, v))})"
                                             for d, v in groups.items()))
    store.set_coverage(len(ids), note)


def evaluate(cfg: EvalConfig, backend: Backend | None = None, prepared: Prepared | None = None) -> Path:
    """Run (or resume) an evaluation; returns the run directory. Finished episodes are never rerun.
    ``prepared``: ``prepare(cfg)``'s result when the caller already has it (it is not prepared twice)."""
    from vla_bench.store import RunStore, final_results

    suite, split, episodes, protocol, manifest, run_dir = prepared or prepare(cfg)
    store = RunStore.open(run_dir, manifest)
    try:
        _record_coverage(store, suite, split, episodes)
        _record_training_overlap(store, cfg, suite, split, episodes)
        job = Job(suite=cfg.suite, suite_options=cfg.suite_options, policy=cfg.policy,
                  policy_options=cfg.policy_options,
                  reset_policy_each_subtask=protocol.reset_policy_each_subtask,
                  video_dir=str(run_dir / "videos") if cfg.video else None,
                  video_fps=protocol.control_hz, episode_timeout=cfg.episode_timeout,
                  policy_workers=cfg.policy_workers, max_batch=cfg.max_batch, max_wait_ms=cfg.max_wait_ms,
                  policy_python=cfg.policy_python, image_size=cfg.image_size, observers=tuple(cfg.observers))
        records = store.records()
        done, attempts = {}, {}
        for r in records:
            attempts[r.episode_id] = max(attempts.get(r.episode_id, 0), r.attempt) + 1
        for r in final_results(records):
            if r.error is None or not (cfg.retry_errors or retryable(r, job.max_attempts)):
                done[r.episode_id] = r
        todo = [e for e in episodes if e.episode_id not in done]
        monitor = stopping.start(store, cfg.stop_when, episodes, done)
        if monitor is not None and monitor.stop_at is not None:
            todo = []  # the finished prefix already satisfies the rule
        progress = _Progress(len(episodes), len(episodes) - len(todo),
                             [done[e.episode_id] for e in episodes if e.episode_id in done], cfg.progress,
                             suite.name)
        backend = backend or make_backend(cfg.backend, cfg.workers, cfg.ray_address)
        guard = _SameFailureGuard()

        def on_result(result: EpisodeResult) -> None:
            store.append(result)
            final = not retryable(result, job.max_attempts)
            progress.update(result, final=final)
            if final:
                guard.check(result)
                if monitor is not None and monitor.add(result):
                    raise stopping.Stop  # dispatch no more episodes

        try:
            if todo:
                backend.run(job, todo, on_result, store.record_policy, attempts)
        except stopping.Stop:
            pass
        finally:
            progress.close()  # also on Ctrl-C/SIGTERM, so the message that follows starts on its own line
            stopping.finish(store, monitor)
    finally:
        store.close()
    return run_dir


class _SameFailureGuard:
    """Stops a run whose first episodes all fail the same way (a policy that cannot work: a wrong class, a
    broken checkpoint), instead of spending hours recording the same error for every episode."""

    FIRST = 3

    def __init__(self) -> None:
        self.seen: list[EpisodeResult] = []
        self.outage = 0

    OUTAGE = 3  # consecutive episodes lost to infrastructure (a policy server gone for good)

    def check(self, result: EpisodeResult) -> None:
        lost = result.error_kind in INFRA_ERRORS
        self.outage = self.outage + 1 if lost else 0
        if self.outage >= self.OUTAGE:
            raise VlaBenchError(
                f"stopping: the last {self.outage} episodes were lost to infrastructure, not the policy:\n  "
                f"{result.error}\nFinished episodes are saved; when the policy server or cluster is back, "
                "rerun the same command (add --retry-errors to rerun the lost ones).")
        if len(self.seen) >= self.FIRST:
            return
        self.seen.append(result)
        if len(self.seen) < self.FIRST or any(r.error is None for r in self.seen):
            return
        kinds = {r.error_kind for r in self.seen}
        keys = {(r.error.split(":", 1)[0], r.error.rsplit("(at ", 1)[-1] if "(at " in r.error else "")
                for r in self.seen}
        if len(keys) == 1 and not kinds & {ErrorKind.CRASH, *INFRA_ERRORS}:
            raise VlaBenchError(
                f"stopping: the first {self.FIRST} episodes all failed the same way, so the policy cannot "
                f"run here:\n  {self.seen[-1].error}\nFinished episodes are saved; fix the policy and rerun "
                "the same command (add --retry-errors to rerun these).")


class _Progress:
    """tqdm bar with elapsed time, ETA, the running success rate (and average length for chains)."""

    def __init__(self, total: int, already: int, prior: list[EpisodeResult], enabled: bool, suite: str):
        self.results = list(prior)
        self.errors = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=already, desc=f"{suite}", unit="ep", dynamic_ncols=True,
                            smoothing=0.1)

    def update(self, result: EpisodeResult, final: bool) -> None:
        if result.error:
            self.errors += final  # the report counts errored episodes, not attempts
            msg = f"episode {result.episode_id} attempt {result.attempt}: {result.error}"
            (self.bar.write if self.bar else print)(("retrying " if not final else "error in ") + msg)
        if not final:
            return
        self.results.append(result)
        if self.bar:
            n = len(self.results)
            sr = sum(r.success for r in self.results) / n
            post = {"success": f"{sr:.1%}"}
            if any(r.subtasks for r in self.results):
                post["avg_len"] = f"{sum(r.subtasks_completed for r in self.results) / n:.2f}"
            if self.errors:
                post["errors"] = self.errors
            self.bar.set_postfix(post)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar:
            self.bar.close()
