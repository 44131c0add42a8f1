"""`make bench`: run every benchmark script in turn and collect their markdown tables.

Each script prints its own table with the machine it ran on; the combined output goes to stdout and to
benchmarks/latest.md. BENCHMARKS.md holds the curated figures and the commands that produced them.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = [
    ("runner overhead and worker scaling", ["bench_runner.py"]),
    ("CALVIN env", ["bench_calvin.py"]),
    ("UD-VLA decoding", ["bench_decoding.py"]),
    ("remote policy round trip", ["bench_remote.py"]),
    ("batched policy service and Ray backend", ["bench_service.py"]),
    ("LIBERO env", ["bench_libero.py"]),
    ("SimplerEnv env", ["bench_simpler.py"]),
]


def main() -> int:
    only = set(sys.argv[1:])
    parts, failed = [], []
    for title, cmd in SCRIPTS:
        if only and cmd[0].removeprefix("bench_").removesuffix(".py") not in only:
            continue
        print(f"## {title}\n", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(HERE / cmd[0]), *cmd[1:]], capture_output=True, text=True)
        out = proc.stdout.strip()
        print(out + f"\n\n({time.perf_counter() - t0:.0f} s)\n", flush=True)
        if proc.returncode != 0:
            failed.append(title)
            print(proc.stderr[-2000:], file=sys.stderr)
        parts.append(f"## {title}\n\n`python benchmarks/{' '.join(cmd)}`\n\n{out}\n")
    (HERE / "latest.md").write_text("\n".join(parts))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
