"""Find suites, policies and CLI commands by name.

Built-in names map to import paths and are imported only when used (so listing names never imports a
simulator). Third parties add their own through the entry-point groups ``vla_bench.suites``,
``vla_bench.policies`` and ``vla_bench.commands`` (value ``"package.module:attr"``), or pass
``"module:attr"`` directly as a suite or policy name. This module's built-in tables are the only place the
core names an adapter.
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable

from vla_bench.types import VlaBenchError

SUITE_GROUP = "vla_bench.suites"
POLICY_GROUP = "vla_bench.policies"
COMMAND_GROUP = "vla_bench.commands"

_BUILTIN_SUITES: dict[str, str] = {
    "calvin": "vla_bench.suites.calvin:CalvinSuite",
    "libero": "vla_bench.suites.libero:LiberoSuite",
    "simpler": "vla_bench.suites.simpler:SimplerSuite",
}
_BUILTIN_POLICIES: dict[str, str] = {
    "random": "vla_bench.adapters.baselines:RandomPolicy",
    "zero": "vla_bench.adapters.baselines:ZeroPolicy",
    "replay": "vla_bench.adapters.baselines:ReplayPolicy",
    "constant": "vla_bench.adapters.floors:ConstantPolicy",
    "mean-trajectory": "vla_bench.adapters.floors:MeanTrajectoryPolicy",
    "blind": "vla_bench.adapters.floors:BlindPolicy",
    "calvin-expert": "vla_bench.suites.calvin.expert:CalvinExpertPolicy",
    "libero-expert": "vla_bench.suites.libero.expert:LiberoExpertPolicy",
    "simpler-expert": "vla_bench.suites.simpler.expert:SimplerExpertPolicy",
    "udvla": "vla_bench.adapters.udvla.policy:UDVLAPolicy",
    "remote": "vla_bench.adapters.remote.client:RemotePolicy",
    "lerobot": "vla_bench.adapters.lerobot.policy:LeRobotPolicy",
}
# `vla-bench NAME ...` subcommands that live with the model they serve or train (a ``Command`` each)
_BUILTIN_COMMANDS: dict[str, str] = {
    "serve": "vla_bench.adapters.remote.commands:SERVE",
    "train": "vla_bench.adapters.udvla.commands:TRAIN",
    "ablate": "vla_bench.adapters.udvla.commands:ABLATE",
}
_extra_suites: dict[str, Callable[..., Any] | str] = {}
_extra_policies: dict[str, Callable[..., Any] | str] = {}


@dataclass(frozen=True)
class Command:
    """A ``vla-bench`` subcommand contributed by a plugin (entry-point group ``vla_bench.commands``).

    ``add_arguments(parser)`` fills its argparse parser and must import nothing heavy (it runs for every
    ``vla-bench`` call); ``run(args)`` does the work and returns the exit code (raise ``VlaBenchError`` for a
    user's mistake)."""

    help: str
    add_arguments: Callable[[Any], Any]
    run: Callable[[Any], int]


def register_suite(name: str, factory: Callable[..., Any] | str) -> None:
    _extra_suites[name] = factory


def register_policy(name: str, factory: Callable[..., Any] | str) -> None:
    _extra_policies[name] = factory


def _entry_points(group: str) -> dict[str, str]:
    try:
        return {ep.name: ep.value for ep in metadata.entry_points(group=group)}
    except Exception:  # pragma: no cover - broken metadata must not break the CLI
        return {}


def _table(kind: str) -> dict[str, Callable[..., Any] | str]:
    if kind == "command":
        table: dict[str, Callable[..., Any] | str] = dict(_entry_points(COMMAND_GROUP))
        table.update(_BUILTIN_COMMANDS)
        return table
    builtin = _BUILTIN_SUITES if kind == "suite" else _BUILTIN_POLICIES
    extra = _extra_suites if kind == "suite" else _extra_policies
    group = SUITE_GROUP if kind == "suite" else POLICY_GROUP
    table = dict(_entry_points(group))
    table.update(builtin)
    table.update(extra)
    return table


def commands(reserved: tuple[str, ...] = ()) -> dict[str, Command]:
    """The plugin commands, built-in ones first. A plugin that cannot be loaded, is not a ``Command`` or takes
    a name in ``reserved`` (the core's own commands) is skipped with a warning: it must not break the CLI."""
    import sys

    out: dict[str, Command] = {}
    for name, target in _table("command").items():
        try:
            cmd = _load(target, "command", name)
        except VlaBenchError as exc:
            print(f"vla-bench: warning: command plugin {name!r} skipped: {exc}", file=sys.stderr)
            continue
        if not isinstance(cmd, Command) or name in reserved:
            why = "is a core command" if name in reserved else f"{target!r} is not a vla_bench.registry.Command"
            print(f"vla-bench: warning: command plugin {name!r} skipped: {why}", file=sys.stderr)
            continue
        out[name] = cmd
    return out


def default_policy(suite: str) -> str:
    """The policy ``eval`` and ``record`` run when none is named: the suite's declared ``expert``, else
    ``random``."""
    return getattr(resolve("suite", suite), "expert", None) or "random"


def suite_names() -> list[str]:
    return sorted(_table("suite"))


def policy_names() -> list[str]:
    return sorted(_table("policy"))


def _load(target: Callable[..., Any] | str, kind: str, name: str) -> Callable[..., Any]:
    if not isinstance(target, str):
        return target
    module, _, attr = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if not module.startswith("vla_bench."):
            if exc.name and (module == exc.name or module.startswith(exc.name + ".")):
                raise VlaBenchError(
                    f"{kind} {name!r}: no module named {exc.name!r}. Check the spelling, and that it is importable "
                    f"from here (installed, or its folder on PYTHONPATH: `python -c 'import {module}'`)."
                ) from None
            raise VlaBenchError(_import_failure(kind, name, module, exc)) from None
        raise VlaBenchError(
            f"{kind} {name!r} needs module {exc.name!r}, which is not installed. "
            f"Install the matching extra, e.g. `pip install -e '.[all]'` (or `make install`)."
        ) from None
    except Exception as exc:  # the module itself is broken: say where, not 20 frames of importlib
        raise VlaBenchError(_import_failure(kind, name, module, exc)) from None
    try:
        return getattr(mod, attr)
    except AttributeError as exc:
        raise VlaBenchError(f"{kind} {name!r}: {module!r} has no attribute {attr!r}") from exc


def raised_where(exc: BaseException) -> str:
    """``Type: message (file, line N: code)`` of the innermost frame: an exception in one line."""
    import linecache
    import traceback

    text = f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
    frames = traceback.extract_tb(exc.__traceback__)
    if frames:
        f = frames[-1]
        code = (f.line or linecache.getline(f.filename, f.lineno)).strip()
        text += f" (at {f.filename}, line {f.lineno}" + (f": {code})" if code else ")")
    return text


def _import_failure(kind: str, name: str, module: str, exc: BaseException) -> str:
    """One paragraph for a module that raised while being imported: the error, the file and line, the hint."""
    import linecache
    import traceback

    where, code = "", ""
    if isinstance(exc, SyntaxError) and exc.filename:
        where, code = f"{exc.filename}, line {exc.lineno}", (exc.text or "").strip()
        what = f"{type(exc).__name__}: {exc.msg}"
    else:
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if "importlib" not in f.filename]
        if frames:
            f = frames[-1]
            where, code = f"{f.filename}, line {f.lineno}", (f.line or linecache.getline(f.filename, f.lineno)).strip()
        what = f"{type(exc).__name__}: {exc}"
    text = f"{kind} {name!r}: importing module {module!r} failed: {what}"
    if where:
        text += f"\n  {where}" + (f"\n    {code}" if code else "")
    return text + (f"\nHint: fix the error above; `python -c 'import {module}'` shows the full traceback.")


def resolve(kind: str, name: str) -> Callable[..., Any]:
    table = _table(kind)
    if name in table:
        return _load(table[name], kind, name)
    if ":" in name:
        return _load(name, kind, name)
    raise VlaBenchError(
        f"unknown {kind} {name!r}; known {_plural(kind)}: {', '.join(sorted(table))} "
        f"(or pass 'module:attr' of your own {kind})"
    )


def _plural(kind: str) -> str:
    return kind[:-1] + "ies" if kind.endswith("y") else kind + "s"


def check_options(kind: str, name: str, options: dict[str, Any]) -> None:
    """Raise if ``name`` is unknown or does not take these options (without constructing anything heavy). A
    factory taking ``**options`` it forwards (e.g. ``blind``'s inner policy) may check them in a classmethod
    ``check_options(options)``."""
    factory = resolve(kind, name)
    _check_signature(kind, name, factory, options)
    hook = getattr(factory, "check_options", None)
    if callable(hook):
        hook(options)


def _check_signature(kind: str, name: str, factory: Callable[..., Any], options: dict[str, Any]) -> None:
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        sig = None
    if sig is not None and not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        accepted = [p for p in sig.parameters if p not in ("self", "cls")]
        unknown = sorted(set(options) - set(accepted))
        if unknown:
            raise VlaBenchError(
                f"{kind} {name!r} has no option(s) {', '.join(unknown)}; "
                f"its options are: {', '.join(accepted) or '(none)'}"
            )
        missing = [p.name for p in sig.parameters.values()
                   if p.default is p.empty and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                   and p.name not in ("self", "cls") and p.name not in options]
        if missing:
            raise VlaBenchError(
                f"{kind} {name!r} needs option(s) {', '.join(missing)} (pass e.g. --{kind}-arg {missing[0]}=...)"
            )


def _construct(kind: str, name: str, factory: Callable[..., Any], options: dict[str, Any]) -> Any:
    _check_signature(kind, name, factory, options)
    return factory(**options)


SUITE_MEMBERS = ("name", "default_split", "report", "packages", "splits", "tasks", "episodes", "protocol",
                 "make_env", "options")


def make_suite(name: str, **options: Any) -> Any:
    suite = _construct("suite", name, resolve("suite", name), options)
    missing = [m for m in SUITE_MEMBERS if not hasattr(suite, m)]
    if missing:  # a third-party suite written against an older contract: say what to add
        raise VlaBenchError(f"suite {name!r} ({type(suite).__name__}) lacks {', '.join(missing)} of the Suite "
                            "contract (vla_bench.suite.Suite; `report` may be vla_bench.suite.default_layout(name), "
                            "`packages` the distributions to record, e.g. ())")
    return suite


def import_asset_modules() -> None:
    """Import the ``assets`` module of every built-in suite and policy package (they register asset packs)."""
    seen = set()
    for target in list(_BUILTIN_SUITES.values()) + list(_BUILTIN_POLICIES.values()):
        module = target.partition(":")[0]
        for package in (module, module.rsplit(".", 1)[0]):
            if package in seen or package in ("vla_bench.suites", "vla_bench.adapters"):
                continue
            seen.add(package)
            try:
                importlib.import_module(f"{package}.assets")
            except ImportError:
                pass


def suite_class(name: str) -> Any | None:
    """The suite's class (or factory) without building it, or None when it cannot be imported here."""
    try:
        return resolve("suite", name)
    except VlaBenchError:
        return None


def make_policy(name: str, **options: Any) -> Any:
    """Build a policy as its class defines it (``policy.as_policy`` adapts a simple one to sessions). A
    constructor that raises is a one-line VlaBenchError naming the policy, the error and where it was raised."""
    factory = resolve("policy", name)
    try:
        policy = _construct("policy", name, factory, options)
    except VlaBenchError:
        raise
    except Exception as exc:
        raise VlaBenchError(f"policy {name!r} could not be built: {raised_where(exc)}") from exc
    if not getattr(policy, "name", None) or getattr(policy, "name") == "policy":
        try:
            policy.name = name
        except AttributeError:
            pass
    return policy


def secret_options(kind: str, name: str) -> frozenset[str]:
    """The secret option names of a policy (``types.secret_names``); the common ones when it cannot be loaded."""
    from vla_bench.types import secret_names

    try:
        return secret_names(resolve(kind, name))
    except Exception:  # reported by whoever builds it
        return secret_names()


def parse_options(items: list[str] | None, what: str = "option",
                  secrets: frozenset[str] | tuple[str, ...] | None = None) -> dict[str, Any]:
    """Parse ``key=value`` strings; values are read as YAML scalars (numbers, bools, lists).

    Values that must stay strings do: secrets (``secrets``: names, default ``types.SECRET_OPTIONS``;
    ``api_key=0123`` is not the octal 83) and digit strings with a leading zero. A malformed list or map
    (``seed=[1,2``) is an error, not a string."""
    import re

    import yaml

    from vla_bench.types import SECRET_OPTIONS

    secret = set(SECRET_OPTIONS if secrets is None else secrets)

    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise VlaBenchError(f"bad {what} {item!r}: write it as key=value")
        key = key.replace("-", "_")
        if value == "" or key in secret or re.fullmatch(r"[+-]?0[0-9_]+", value):
            out[key] = value
            continue
        try:
            out[key] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            if value.lstrip()[:1] in "[{":
                raise VlaBenchError(f"bad {what} {item!r}: {value!r} is not a valid list or map "
                                    f"({str(exc).splitlines()[0]})") from None
            out[key] = value
    return out
