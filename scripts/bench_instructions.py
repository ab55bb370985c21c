"""Instructions per env step (valgrind's callgrind): mset-env's single env against mpe2's simple_spread.

    python scripts/bench_instructions.py [--drones 4] [--skip-mpe2]

Wall-clock figures move with the machine's load; instruction counts do not (to about 1 %). Each
env is run under ``valgrind --tool=callgrind`` twice, for a short and a long run with the same
pre-sampled random actions as ``scripts/bench_env.py``, and the difference of the two totals over
the difference of the step counts is its cost per step, without start-up and reset. Needs
``valgrind`` on the PATH (and ``pip install mpe2`` for the comparison). Counts depend on the
Python and NumPy builds: compare within one machine and one environment.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SHORT, LONG = 300, 2300  # steps of the two runs


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drones", type=int, default=4, help="drones (agents) per env (default 4)")
    parser.add_argument("--skip-mpe2", action="store_true", help="do not measure mpe2 simple_spread")
    parser.add_argument("--run", choices=("mset", "mpe2"), help=argparse.SUPPRESS)  # one run, under valgrind
    parser.add_argument("--steps", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.drones < 1:
        parser.error(f"--drones must be >= 1, got {args.drones}")
    return args


def step_env(which: str, n: int, steps: int) -> None:
    """Step one env ``steps`` times (the body run under valgrind)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_env

    run = bench_env.mset_parallel(n) if which == "mset" else bench_env.mpe2_parallel(n)
    run(steps)


def collected(which: str, n: int, steps: int, out_dir: str) -> int:
    """Instructions of one run of ``steps`` steps (callgrind's total, start-up included)."""
    cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_dir}/{which}.{steps}.out",
           sys.executable, __file__, "--run", which, "--steps", str(steps), "--drones", str(n)]
    env = dict(os.environ, PYTHONHASHSEED="0")  # the same dict layouts in every run
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    found = re.search(r"Collected : (\d+)", proc.stderr)
    if proc.returncode != 0 or found is None:
        raise SystemExit(f"valgrind run of {which} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    return int(found.group(1))


def per_step(which: str, n: int) -> float:
    with tempfile.TemporaryDirectory() as out_dir:
        return (collected(which, n, LONG, out_dir) - collected(which, n, SHORT, out_dir)) / (LONG - SHORT)


def main() -> None:
    args = parse_args()
    if args.run:
        step_env(args.run, args.drones, args.steps)
        return
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind is not on the PATH (Debian/Ubuntu: apt install valgrind)")
    import numpy

    print(f"python {sys.version.split()[0]}, numpy {numpy.__version__}; {args.drones} drones, "
          f"difference of {LONG}- and {SHORT}-step runs")
    mset = per_step("mset", args.drones)
    print(f"mset-env single env: {mset / 1e6:.3f} million instructions per step")
    if not args.skip_mpe2:
        mpe2 = per_step("mpe2", args.drones)
        print(f"mpe2 simple_spread: {mpe2 / 1e6:.3f} million instructions per step ({mpe2 / mset:.1f}x mset-env's)")


if __name__ == "__main__":
    main()
