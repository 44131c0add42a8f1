"""`vla-bench`: the core's commands eval, record, report, compare, robustness, plan, list and assets, plus the
commands plugins contribute (``registry.commands``): serve (the remote adapter), train and ablate (UD-VLA)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from vla_bench import __version__
from vla_bench.types import VlaBenchError


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a policy on a suite (resumes if the run directory exists)")
    from vla_bench.runner import add_selection_arguments

    add_selection_arguments(p)
    p.add_argument("--policy", help="policy name (see `vla-bench list`) or module:Class (default: the suite's "
                                    "scripted expert, e.g. calvin-expert; random for a suite without one)")
    p.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE", help="policy option")
    p.add_argument("--allow-train-episodes", action="store_true",
                   help="evaluate episodes the policy was trained on (refused by default; a deviation of the run)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (0 = run in this process)")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="where workers run")
    p.add_argument("--ray-address", help="Ray cluster to join with --backend ray (auto, HOST:PORT; default: "
                                         "start a local one)")
    p.add_argument("--policy-workers", type=int, default=0,
                   help="serve the policy from N processes that batch the requests of all env workers "
                        "(0 = every env worker builds its own copy)")
    p.add_argument("--policy-python", metavar="PYTHON",
                   help="run the policy services (--policy-workers) under this interpreter, e.g. another venv's "
                        "bin/python with vla-bench installed there (pip install -e <repo> --no-deps + core deps)")
    p.add_argument("--max-batch", type=int, default=8, help="largest batch a policy service runs (default 8)")
    p.add_argument("--max-wait-ms", type=float, default=20.0,
                   help="longest a request waits for others to join its batch (default 20 ms; a batch runs at "
                        "once when every open episode is waiting)")
    p.add_argument("--device", help="device for the policy's model (e.g. cuda, cuda:1); passed as its device option")
    p.add_argument("--run-name", help="run directory name (default: SUITE-SPLIT-POLICY)")
    p.add_argument("--results-dir", default="results", help="parent folder of run directories")
    p.add_argument("--label", help="name of this run's row in reports (default: the policy name)")
    p.add_argument("--video", action="store_true", help="write one mp4 per episode into RUN/videos/")
    p.add_argument("--retry-errors", action="store_true", help="on resume, run errored episodes again")
    p.add_argument("--episode-timeout", type=float, help="fail an episode that runs longer (seconds)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-report", action="store_true", help="do not print the results table at the end")
    p.add_argument("--stop-when", action="append", default=[], metavar="RULE",
                   help="stop early, anytime-valid (docs/statistics.md): halfwidth<W (the success interval is "
                        "narrower than ±W), above:R / below:R (the rate is known to be above / below R), "
                        "decided:R (either); repeatable: stop when any holds")


def _cmd_eval(args) -> int:
    from vla_bench import registry
    from vla_bench.registry import parse_options
    from vla_bench.runner import EvalConfig, evaluate, selection_from_args

    if args.policy is None:
        args.policy = registry.default_policy(args.suite)
    cfg = EvalConfig(**selection_from_args(args), policy=args.policy,
                     policy_options=parse_options(args.policy_arg, "--policy-arg",
                                                  registry.secret_options("policy", args.policy)),
                     allow_train_episodes=args.allow_train_episodes,
                     workers=args.workers, backend=args.backend, run_name=args.run_name,
                     results_dir=args.results_dir, video=args.video, retry_errors=args.retry_errors,
                     episode_timeout=args.episode_timeout, progress=not args.no_progress, label=args.label,
                     policy_workers=args.policy_workers, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
                     policy_python=args.policy_python, device=args.device, ray_address=args.ray_address)
    if args.stop_when:
        from vla_bench.stopping import parse_rule

        cfg.stop_when = tuple(parse_rule(r).text for r in args.stop_when)  # a bad rule fails before any episode
    run_dir = evaluate(cfg)
    print(f"results: {run_dir}")
    if not args.no_report:
        from vla_bench.report import build_tables, load_runs, to_markdown, write_report

        from vla_bench.fileio import WriteError

        runs = load_runs([run_dir])
        tables = build_tables(runs)
        try:
            write_report(tables, run_dir, runs)
        except WriteError as exc:  # the episodes are saved: say so, and how to get the report
            raise VlaBenchError(f"{exc}. The run is saved; write its report elsewhere with: vla-bench report "
                                f"{run_dir} --out FOLDER") from None
        _eval_html(runs, run_dir)
        print(to_markdown(tables))
    return 0


def _eval_html(runs, run_dir: Path) -> None:
    """What a run leaves behind: RUN/report.html (videos linked, embedded only while small; cheap)."""
    try:
        from vla_bench.html_report import HtmlOptions, write_html

        write_html(runs, Path(run_dir) / "report.html", HtmlOptions(reference=True, budget_mb=10))
    except Exception as exc:  # the run is saved; a report problem must not look like a failed run
        print(f"warning: could not write {run_dir}/report.html: {exc}", file=sys.stderr)


def _cmd_report(args) -> int:
    from vla_bench.report import build_tables, load_runs, to_json, to_markdown, write_report

    runs = load_runs(args.runs)
    tables = build_tables(runs, reference=args.reference, ci=not args.no_ci)
    out = Path(args.out) if args.out else (Path(args.runs[0]) if len(args.runs) == 1 else Path("results/report"))
    paths = write_report(tables, out, runs, claim=("report.html",) if args.format == "html" else ())
    if args.format == "html":
        from vla_bench.html_report import HtmlOptions, write_html

        opts = HtmlOptions(reference=args.reference, ci=not args.no_ci, failures=args.gallery,
                           successes=max(1, args.gallery // 2) if args.gallery else 0, budget_mb=args.max_mb)
        path, stats = write_html(runs, out / "report.html", opts)
        paths.append(path)
        print(f"{path} ({stats.bytes / 1e6:.1f} MB; {stats.plots} plots; videos: {stats.videos_embedded} embedded, "
              f"{stats.videos_linked} linked, {stats.left_out} not in the gallery)")
    elif args.format == "md":
        print(to_markdown(tables))
    elif args.format == "json":
        print(to_json(tables))
    else:
        for t in tables:
            print(f"# {t.name}")
            print(t.frame.to_csv(index=False))
    print(f"written: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


def _cmd_list(args) -> int:
    from vla_bench import registry

    if not args.suite:
        print("suites:   " + ", ".join(registry.suite_names()))
        print("policies: " + ", ".join(registry.policy_names()))
        return 0
    from vla_bench.suite import check_split

    suite = registry.make_suite(args.suite, **registry.parse_options(args.suite_arg, "--suite-arg"))
    split = check_split(suite, args.split)
    if args.episodes:
        eps = suite.episodes(split)
        if args.json:
            json.dump([e.to_dict() for e in eps], sys.stdout, indent=1)
            print()
        else:
            for e in eps:
                print(f"{e.index:5d}  {e.episode_id}  seed={e.seed}  " + " -> ".join(e.subtasks))
        return 0
    if args.json:
        print(json.dumps({"suite": suite.name, "splits": suite.splits(), "split": split,
                          "tasks": suite.tasks(split), "protocol": suite.protocol(split).to_dict()}, indent=1))
        return 0
    print(f"suite {suite.name}; splits: {', '.join(suite.splits())} (default {suite.default_split})")
    if suite.report.split_groups:
        _print_split_groups(suite)
    print(f"tasks of {split} ({len(suite.tasks(split))}):")
    for t in suite.tasks(split):
        print(f"  {t}")
    proto = suite.protocol(split)
    print(f"protocol {proto.version} (fingerprint {proto.fingerprint()}): "
          + ", ".join(f"{k}={v}" for k, v in proto.constants.items()))
    if proto.deviations:
        print("deviations: " + "; ".join(proto.deviations))
    return 0


def _print_split_groups(suite) -> None:
    """The suite's splits under the titles of its layout's ``split_groups``, each with its episode count."""
    splits = suite.splits()
    groups = [(t, [x for x in g if x in splits]) for t, g in suite.report.split_groups]
    rest = [x for x in splits if not any(x in g for _, g in groups)]
    for title, members in groups + ([("other", rest)] if rest else []):
        counts = [len(suite.episodes(x)) for x in members]
        print(f"{title} ({len(members)} splits, {sum(counts)} episodes):")
        for x, n in zip(members, counts):
            print(f"  {x:<28} {n:5d} episodes, {len(suite.tasks(x))} tasks")


def _cmd_assets(args) -> int:
    from vla_bench import assets

    packs = assets.known_packs()
    if args.action in ("fetch", "manifest"):
        if not args.name or args.name not in packs:
            raise VlaBenchError(f"name the pack to {args.action}: one of {', '.join(sorted(packs))}")
        if args.action == "fetch":
            assets.fetch(args.name)
        else:
            path = assets.write_pack_manifest(packs[args.name])
            print(f"{args.name}: wrote {len(json.loads(Path(path).read_text()))} checksums to {path}")
        return 0
    if args.name and args.name not in packs:
        raise VlaBenchError(f"unknown asset pack {args.name!r}; known: {', '.join(sorted(packs))}")
    roots = assets.candidate_roots()
    print("asset roots, in order: " + "; ".join(f"{label} = {root}" for label, root in roots))
    failed = 0
    for name, pack in sorted(packs.items()):
        if args.name and name != args.name:
            continue
        try:
            folders = assets.pack_folders(pack)
            status = "found at " + ", ".join(str(f) for f in folders.values())
            if args.action == "verify":
                if pack.manifest:
                    res = assets.check_pack(pack, folders)
                    if res.bad:
                        failed += 1
                        print(f"{name}: FAILED: {len(res.bad)} of {res.files} files differ from {pack.manifest}:")
                        for p, why in res.bad:
                            print(f"  {p}: {why}")
                        print(f"  fix: {pack.fix or f'vla-bench assets fetch {name}'}")
                        continue
                    status += f", {res.files} files ok (digest {res.digest[:12]})"
                    if res.unpinned_differ:
                        status += (f"; {len(res.unpinned_differ)} unpinned file(s) differ from the shared "
                                   f"stand-ins: {', '.join(res.unpinned_differ)}")
                else:
                    status += f", {len(assets.verify(pack, folders[''] if '' in folders else folders))} checksums ok"
        except VlaBenchError as exc:
            if args.action == "verify":
                failed += 1
                print(f"{name}: FAILED: {exc}")
                continue
            status = "MISSING"
        print(f"{name}: {status}")
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vla-bench", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vla-bench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_eval(sub)
    p = sub.add_parser("report", help="tables from one or more run directories")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--format", choices=["md", "csv", "json", "html"], default="md",
                   help="what to print; html: also write OUT/report.html (one self-contained file)")
    p.add_argument("--reference", action="store_true", help="add the published rows of the UD-VLA paper")
    p.add_argument("--no-ci", action="store_true", help="omit the 95%% intervals")
    p.add_argument("--out", help="folder for report.md/.json/.csv (default: the run dir, or results/report)")
    p.add_argument("--gallery", type=int, default=12, metavar="N",
                   help="html: first N failed and N/2 successful episodes with a video per run (default 12)")
    p.add_argument("--max-mb", type=float, default=25.0, metavar="MB",
                   help="html: size budget; videos beyond it are linked, not embedded (default 25)")
    p = sub.add_parser("compare", help="paired comparison of two runs of the same protocol (B vs A)")
    p.add_argument("run_a", help="run directory A (the baseline)")
    p.add_argument("run_b", help="run directory B")
    p.add_argument("--format", choices=["md", "json", "html"], default="md",
                   help="what to print; html: write OUT/compare.html and print its path")
    p.add_argument("--out", help="folder for compare.md/.json/.html (default: none; results/compare for html)")
    p = sub.add_parser("robustness", help="one policy on a base split and its perturbations: success and drop")
    p.add_argument("base_run", help="run directory on the base split")
    p.add_argument("perturbed_runs", nargs="+", help="run directories on perturbed splits")
    p.add_argument("--format", choices=["md", "json"], default="md")
    p.add_argument("--no-reference", action="store_true", help="leave out the published rows")
    p.add_argument("--out", help="folder for robustness.md/.json (default: none)")
    p = sub.add_parser("list", help="suites and policies; a suite's splits, tasks, protocol and episodes")
    p.add_argument("suite", nargs="?")
    p.add_argument("--split")
    p.add_argument("--suite-arg", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--episodes", action="store_true", help="print every episode spec of the split")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("assets", help="where assets resolve from; fetch or verify them")
    p.add_argument("action", nargs="?", choices=["show", "fetch", "verify", "manifest"], default="show",
                   help="show: where packs resolve; verify: check every file against the committed manifest; "
                        "fetch NAME: download; manifest NAME: rewrite NAME's manifest from the files here "
                        "(maintainers, after an intended change of the pinned files)")
    p.add_argument("name", nargs="?")
    from vla_bench.plan import add_parser as add_plan_parser

    add_plan_parser(sub)
    from vla_bench.record import add_record_parser

    add_record_parser(sub)
    # Commands that live with a model (train, ablate) or a transport (serve): plugins (registry.commands).
    from vla_bench import registry

    for name, cmd in registry.commands(reserved=tuple(COMMANDS)).items():
        p = sub.add_parser(name, help=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(plugin=cmd)
    return parser


def _cmd_compare(args) -> int:
    from vla_bench import compare

    c = compare.compare_paths(args.run_a, args.run_b)
    out = Path(args.out) if args.out else (Path("results/compare") if args.format == "html" else None)
    paths = compare.write(c, out) if out is not None else []
    if args.format == "html":
        print(paths[2])
    else:
        print(compare.to_markdown(c) if args.format == "md" else compare.to_json(c))
    if paths:
        print(f"written: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


def _cmd_robustness(args) -> int:
    from vla_bench import compare

    r = compare.robustness_paths(args.base_run, args.perturbed_runs, reference=not args.no_reference)
    print(compare.robustness_markdown(r) if args.format == "md" else compare.robustness_json(r))
    if args.out:
        paths = compare.write_robustness(r, Path(args.out))
        print(f"written: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


# The core's own commands; plugin commands (serve, train, ablate, third parties') run through args.plugin.
COMMANDS = {"eval": _cmd_eval, "report": _cmd_report, "list": _cmd_list, "assets": _cmd_assets,
            "compare": _cmd_compare, "robustness": _cmd_robustness, "record": lambda a: _record(a),
            "plan": lambda a: _plan(a)}


def _plan(args) -> int:
    from vla_bench.plan import cmd_plan

    return cmd_plan(args)


def _record(args) -> int:
    from vla_bench.record import cmd_record

    return cmd_record(args)


def _sigterm_as_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # a scheduler's SIGTERM ends a run like Ctrl-C: record kept, resume hint


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    try:
        plugin = getattr(args, "plugin", None)
        return plugin.run(args) if plugin is not None else COMMANDS[args.command](args)
    except VlaBenchError as exc:
        print(f"vla-bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vla-bench: interrupted; finished episodes are saved, rerun the same command to resume",
              file=sys.stderr)
        return 130
    except BrokenPipeError:
        os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
