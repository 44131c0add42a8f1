"""The core knows no adapter: CLI commands come from plugins (entry-point group ``vla_bench.commands``),
like suites and policies, and only ``registry.py``'s built-in tables name an adapter."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_no_core_module_imports_an_adapter_outside_the_registry_tables():
    offenders = []
    for path in sorted((ROOT / "vla_bench").glob("*.py")):
        if path.name == "registry.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"\b(import|from)\s+vla_bench\.adapters\b|\bimport\s+adapters\b", line) or \
                    re.search(r"""['"]vla_bench\.adapters\.""", line) or re.search(r"""==\s*['"]udvla['"]""", line):
                offenders.append(f"{path.name}:{n}: {line.strip()}")
    assert not offenders, offenders


def _plugin(tmp_path: Path, target: str, module: str) -> dict[str, str]:
    """A real installed distribution (dist-info with entry_points.txt) on PYTHONPATH."""
    dist = tmp_path / "hello_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hello-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[vla_bench.commands]\nhello = {target}\n")
    (tmp_path / "hello_plugin.py").write_text(textwrap.dedent(module))
    return {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _cli(*args, env):
    return subprocess.run([sys.executable, "-m", "vla_bench.cli", *args], capture_output=True, text=True, env=env,
                          timeout=120)


def test_a_third_party_command_is_a_subcommand(tmp_path):
    env = _plugin(tmp_path, "hello_plugin:HELLO", """
        from vla_bench.registry import Command

        def add(p):
            p.add_argument("--name", default="world")

        def run(args):
            print(f"hello {args.name}")
            return 3

        HELLO = Command(help="say hello", add_arguments=add, run=run)
    """)
    out = _cli("hello", "--name", "robot", env=env)
    assert out.returncode == 3 and out.stdout.strip() == "hello robot", out.stderr
    assert "say hello" in _cli("--help", env=env).stdout


def test_a_broken_or_clashing_plugin_is_skipped_and_the_cli_still_works(tmp_path):
    env = _plugin(tmp_path, "hello_plugin:NOT_THERE", "x = 1\n")
    out = _cli("plan", "rate", "--p", "0.9", "--halfwidth", "0.1", env=env)
    assert out.returncode == 0, out.stderr
    assert "command plugin 'hello' skipped" in out.stderr and "has no attribute 'NOT_THERE'" in out.stderr
    assert "Traceback" not in out.stderr


def test_builtin_plugin_commands_are_listed_and_parse_without_their_extras_loaded():
    from vla_bench import registry

    cmds = registry.commands(reserved=("eval",))
    assert {"serve", "train", "ablate"} <= set(cmds)
    assert all(isinstance(c, registry.Command) for c in cmds.values())
    out = subprocess.run([sys.executable, "-c", "import sys; from vla_bench.cli import build_parser; "
                          "build_parser().parse_args(['train', 'udvla', '--data', 'd', '--out', 'o']); "
                          "print('torch' in sys.modules)"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr  # parsers import no model code


def test_eval_without_policy_runs_the_suites_expert(tmp_path):
    """`vla-bench eval` and `record` default to the suite's declared expert (as `make eval` does); a suite that
    declares none (the toy suite) gets random."""
    import json

    from vla_bench import registry
    from vla_bench.cli import main

    assert registry.default_policy("calvin") == "calvin-expert"
    assert registry.default_policy("libero") == "libero-expert"
    assert registry.default_policy("simpler") == "simpler-expert"
    assert registry.default_policy("vla_bench.testing:ToySuite") == "random"
    rc = main(["eval", "--suite", "calvin", "--episodes", "1", "--workers", "0", "--no-progress", "--no-report",
               "--results-dir", str(tmp_path), "--run-name", "default"])
    assert rc == 0
    manifest = json.loads((tmp_path / "default" / "manifest.json").read_text())
    assert manifest["policy"] == "calvin-expert"
