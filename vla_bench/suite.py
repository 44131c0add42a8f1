"""The Suite and episode-env contracts (typing.Protocol: suites need not inherit from anything), and the
data a suite declares about its report (metric columns, reference rows, breakdowns).

The core never names a suite: a suite's tables come from its ``report`` layout, so a new benchmark gets its
table, its published rows and its deviations without a line changed here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from vla_bench.types import ActionSpec, EpisodeSpec, EvalProtocol, Observation, StepResult, VlaBenchError


@dataclass(frozen=True)
class EnvConfig:
    """How the runner wants an env built. ``cameras=None`` means the suite's official cameras;
    ``()`` means render nothing (state-only, e.g. for a privileged expert without video)."""

    cameras: tuple[str, ...] | None = None
    image_size: int | None = None
    depth: bool = False
    privileged: bool = False


# ------------------------------------------------------------------------------------------ report layout

@dataclass(frozen=True)
class Column:
    """One cell of a summary row.

    ``metric``: ``"success"`` (success rate), ``"chain:<i>"`` (fraction of episodes whose first i subtasks
    succeeded), ``"avg_len"`` (mean subtasks completed, normal 95% CI), ``"flag:<key>"`` (rate of a boolean
    per-episode metric), ``"mean"`` (mean of the columns named in ``of``; empty unless all are there),
    ``"n"`` (episodes counted). ``split``/``task`` restrict the cell to that split's / task's episodes.
    ``pct``: show a rate as a percentage (else a fraction with 3 digits). ``ci``: show its interval.
    ``reference``: the column of the suite's reference CSV (fractions) holding the published value.
    """

    title: str
    metric: str = "success"
    split: str | None = None
    task: str | None = None
    of: tuple[str, ...] = ()
    pct: bool = True
    ci: bool = True
    reference: str | None = None


@dataclass(frozen=True)
class Table:
    """One table of a suite's report.

    ``kind``: ``"summary"`` (one row per method, or per method and split when ``split_column`` is set),
    ``"per_task"`` (success of every task) or ``"per_subtask"`` (chains: each subtask reached counts as an
    attempt, the one that ended the chain as its failure) or ``"outcomes"`` (the failure breakdown: episodes
    per outcome category of the layout's ``outcomes``, per task or, with ``group``, per value of that
    per-episode metric, e.g. ``"failed_subtask"``, headed ``group_title``; see ``vla_bench.outcome``).
    ``reference``: add the published rows.
    """

    name: str
    title: str
    kind: Literal["summary", "per_task", "per_subtask", "outcomes"] = "summary"
    columns: tuple[Column, ...] = ()
    split_column: str | None = None
    reference: bool = False
    notes: tuple[str, ...] = ()
    group: str | None = None
    group_title: str | None = None


@dataclass(frozen=True)
class ReportLayout:
    """What a suite's report shows. ``split_titles`` renames splits in cells and column headers;
    ``reference_csv``: a file name in ``vla_bench/reference/`` (package data; or an absolute path) with one
    published row per method (column ``method``; ``reference_split`` names its split column, if any).

    The HTML report's plots (``vla_bench.html_report``): ``plots`` names the kinds drawn, each a generic
    function of this layout: ``"rates"`` (a bar chart of every summary table's rate columns, Wilson
    whiskers), ``"chain_length"`` (how many subtasks in a row each episode completed; only when
    ``chain_length > 1``), ``"breakdown"`` (one bar per task / subtask of every per_task / per_subtask
    table). ``plot_reference``: the published methods drawn beside ours (``None``: all of them).

    ``split_groups``: optional ``((title, (split, ...)), ...)``: how ``vla-bench list SUITE`` groups the splits
    (e.g. a benchmark's standard splits and its perturbations); splits in no group are listed under "other".
    ``robustness_reference``: a CSV in ``vla_bench/reference/`` with columns ``method,split,success,source``
    (long format): published success per split, shown beside ``vla-bench robustness`` tables.
    ``outcomes``: the failure categories (``vla_bench.outcome.Outcome``: key, title, description) a failed
    episode's ``metrics["outcome"]`` holds; an ``"outcomes"`` table breaks failures down by them."""

    tables: tuple[Table, ...]
    split_titles: dict[str, str] = field(default_factory=dict, hash=False)
    reference_csv: str | None = None
    reference_split: str | None = None
    chain_length: int = 1
    plots: tuple[str, ...] = ("rates", "chain_length", "breakdown")
    plot_reference: tuple[str, ...] | None = None
    split_groups: tuple[tuple[str, tuple[str, ...]], ...] = ()
    robustness_reference: str | None = None
    outcomes: tuple[Any, ...] = ()  # vla_bench.outcome.Outcome: the failure categories episodes record


def default_layout(suite: str) -> ReportLayout:
    """For a suite that declares nothing: success rate per method and split, and per task."""
    return ReportLayout(tables=(
        Table(suite, f"{suite}: success rate", columns=(Column("Success"), Column("N", "n"), Column("Errors", "errors")),
              split_column="Split"),
        Table(f"{suite}_per_task", f"{suite}: success per task", kind="per_task"),
    ))


# ------------------------------------------------------------------------------------------ contracts

@runtime_checkable
class EpisodeEnv(Protocol):
    """One simulator instance, reused across episodes (a worker builds one and resets it per episode).

    ``reset(episode)`` puts the simulator in the episode's initial state and returns the first observation;
    ``step(action)`` executes ONE action of ``action_spec.dim`` values. For chains (CALVIN) the env runs the
    subtask sequence itself: it checks the current subtask's success after every step, moves to the next
    subtask (``StepResult.subtask_changed``) and ends the episode at the first subtask that runs out of steps.
    ``summary()`` after an episode: ``{"subtasks": [SubtaskResult...], "metrics": {name: JSON value}}``.
    A bad action (shape, NaN) raises ``ActionError``; any other user mistake ``VlaBenchError``.
    """

    action_spec: ActionSpec

    def reset(self, episode: EpisodeSpec) -> Observation: ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def summary(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


@runtime_checkable
class Suite(Protocol):
    """A benchmark: its splits, its official episode lists and protocol, its report, a factory for its env.

    Listing episodes and protocols must not import the simulator (so `vla-bench list` and reports work
    without it); only ``make_env`` does. ``report`` is class-level data (the report reads it without
    building the suite); ``packages`` names the distributions whose versions the manifest records.
    ``expert`` (optional, class-level): the registered name of the suite's scripted expert, the policy
    ``vla-bench eval`` and ``record`` run when none is named.
    """

    name: str
    default_split: str
    report: ReportLayout
    packages: tuple[str, ...]

    def splits(self) -> list[str]: ...

    def tasks(self, split: str) -> list[str]: ...  # in the split's official order: a task's id is its index

    def episodes(self, split: str) -> list[EpisodeSpec]: ...

    def protocol(self, split: str) -> EvalProtocol: ...

    def make_env(self, config: EnvConfig) -> EpisodeEnv: ...

    def options(self) -> dict[str, Any]: ...


def check_split(suite: Suite, split: str | None) -> str:
    split = split or suite.default_split
    if split not in suite.splits():
        raise VlaBenchError(
            f"unknown split {split!r} for suite {suite.name!r}; choose one of: {', '.join(suite.splits())}"
        )
    return split
