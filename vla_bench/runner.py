"""The `evaluate` driver: select the official episodes, open (or resume) the run, hand the episodes to a
backend, record every attempt, show progress.

The episode loop is in ``episode.py``, the worker pools in ``backends.py``, the manifest and results store
in ``store.py``. The driver is the only writer of the run's results, so resuming never duplicates an
episode, whatever backend ran it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from vla_bench import registry
from vla_bench.backends import Backend, make_backend
from vla_bench.episode import Job, retryable
from vla_bench.suite import check_split
from vla_bench.types import EpisodeResult, EpisodeSpec, VlaBenchError


@dataclass
class EvalConfig:
    suite: str
    policy: str
    split: str | None = None
    suite_options: dict[str, Any] = field(default_factory=dict)
    policy_options: dict[str, Any] = field(default_factory=dict)
    episodes: int | None = None
    episodes_per_task: int | None = None
    tasks: list[str] | None = None
    workers: int = 1
    backend: str = "local"
    run_name: str | None = None
    results_dir: str = "results"
    video: bool = False
    retry_errors: bool = False
    episode_timeout: float | None = None
    progress: bool = True
    label: str | None = None


def select_episodes(suite, split: str, episodes: int | None = None, episodes_per_task: int | None = None,
                    tasks: Iterable[str] | None = None) -> list[EpisodeSpec]:
    """The official episode list of a split, narrowed to tasks, the first N per task, then the first N."""
    eps = suite.episodes(split)
    if tasks:
        known = set(suite.tasks(split))
        unknown = [t for t in tasks if t not in known]
        if unknown:
            raise VlaBenchError(
                f"unknown task(s) {', '.join(unknown)} in {suite.name}/{split}; known tasks: {', '.join(sorted(known))}"
            )
        wanted = set(tasks)
        eps = [e for e in eps if e.task in wanted]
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


def prepare(cfg: EvalConfig):
    """Validate the config and build the manifest without running anything (cheap, no simulator)."""
    from vla_bench.store import build_manifest

    suite = registry.make_suite(cfg.suite, **cfg.suite_options)
    split = check_split(suite, cfg.split)
    episodes = select_episodes(suite, split, cfg.episodes, cfg.episodes_per_task, cfg.tasks)
    protocol = suite.protocol(split)
    registry.check_options("policy", cfg.policy, cfg.policy_options)
    manifest = build_manifest(suite, cfg.suite, split, protocol, cfg.policy, cfg.policy_options, episodes,
                              selection={"episodes": cfg.episodes, "episodes_per_task": cfg.episodes_per_task,
                                         "tasks": cfg.tasks}, label=cfg.label)
    name = cfg.run_name or _slug(f"{suite.name}-{split}-{cfg.policy}")
    return suite, split, episodes, protocol, manifest, Path(cfg.results_dir) / name


def evaluate(cfg: EvalConfig, backend: Backend | None = None) -> Path:
    """Run (or resume) an evaluation; returns the run directory. Finished episodes are never rerun."""
    from vla_bench.store import RunStore, final_results

    suite, split, episodes, protocol, manifest, run_dir = prepare(cfg)
    store = RunStore.open(run_dir, manifest)
    try:
        job = Job(suite=cfg.suite, suite_options=cfg.suite_options, policy=cfg.policy,
                  policy_options=cfg.policy_options,
                  reset_policy_each_subtask=protocol.reset_policy_each_subtask,
                  video_dir=str(run_dir / "videos") if cfg.video else None,
                  video_fps=protocol.control_hz, episode_timeout=cfg.episode_timeout)
        done = {}
        for r in final_results(store.records()):
            if r.error is None or not (cfg.retry_errors or retryable(r, job.max_attempts)):
                done[r.episode_id] = r
        todo = [e for e in episodes if e.episode_id not in done]
        progress = _Progress(len(episodes), len(episodes) - len(todo),
                             [done[e.episode_id] for e in episodes if e.episode_id in done], cfg.progress,
                             suite.name)
        backend = backend or make_backend(cfg.backend, cfg.workers)

        def on_result(result: EpisodeResult) -> None:
            store.append(result)
            progress.update(result, final=not retryable(result, job.max_attempts))

        if todo:
            backend.run(job, todo, on_result, store.record_policy)
        progress.close()
    finally:
        store.close()
    return run_dir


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
            self.errors += 1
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
