"""Mission loading, start placement and env reset at scale: wall time and peak memory.

    python scripts/bench_scale.py [--rows 100000] [--drones 1000 10000] [--timeout 120]

Every case runs in a fresh child process, so that its peak resident memory (``ru_maxrss``) is its
own; the table shows it next to the child's memory just before the measured step (Python, NumPy
and the package imported). Cases:

- ``load_mset_csv``: write an M-SET mission CSV of ``--rows`` SENSE rows on a regular 1 m grid
  plus four BASE rows at its corners, then load it (the write is timed apart);
- ``start_positions``: ``geometry.start_positions`` for Crazyflie-sized drones (radius 0.05 m,
  0.125 m apart) on ``grid10x10`` with its 4 default bases. A drone count that cannot fit in that
  arena at all (an area bound) is said so; the script then times how quickly the "no room" error
  comes and places the drones on ``grid10x10`` with 1 m cells instead (same bases, an arena four
  times larger);
- ``env reset``: ``mset_env.parallel_env(mission, n_drones=n)``, then one timed ``reset(seed=0)``;
  skipped when the env cannot be imported, reported as such when it exceeds ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RADIUS_M = 0.05  # Crazyflie 2.1
SPACING_M = 2.5 * RADIUS_M  # geometry.START_SPACING_RADII radii between drones that share a base
SMALL, LARGE = "grid10x10", "grid10x10-1m"  # 0.5 m cells (a 6 x 6 m arena); 1 m cells (12 x 12 m)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=100_000, help="SENSE rows in the mission CSV")
    parser.add_argument("--drones", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per child process")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    return parser.parse_args()


def build_mission(name: str):
    import mset_env
    from mset_env.missions import resolve_mission

    return mset_env.grid(10, 10, cell_size_m=1.0) if name == LARGE else resolve_mission(name)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def packing_bound(mission) -> int:
    """An upper bound on the drones that fit: discs of diameter ``SPACING_M`` around their centres
    are disjoint and lie in the free rectangle (``RADIUS_M`` from the walls) grown by half a
    spacing on every side."""
    xmin, ymin, xmax, ymax = mission.arena
    width = xmax - xmin - 2 * RADIUS_M + SPACING_M
    height = ymax - ymin - 2 * RADIUS_M + SPACING_M
    return int(width * height / (math.pi * SPACING_M**2 / 4))


# ----------------------------------------------------------------------------- measured in a child


def measure_load(rows: int) -> dict:
    from mset_env.missions import load_mset_csv

    side = math.ceil(math.sqrt(rows))
    top = (rows - 1) // side + 1
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"mission{rows}.csv"
        before = rss_mb()
        start = time.perf_counter()
        with path.open("w") as out:
            out.write("type,id,x,y,z,value\n")
            for k in range(rows):
                out.write(f"SENSE,{k},{k % side},{k // side},1,{k % 10 + 1}\n")
            for b, (x, y) in enumerate([(-1, -1), (side, -1), (side, top), (-1, top)]):
                out.write(f"BASE,{b},{x},{y},0,0\n")
        write_s = time.perf_counter() - start
        start = time.perf_counter()
        mission = load_mset_csv(path)
        seconds = time.perf_counter() - start
    return {"seconds": seconds, "rss_before_mb": before, "peak_rss_mb": rss_mb(),
            "result": f"{mission.n_cells:,} cells, {mission.n_bases} bases (written in {write_s:.2f} s)"}


def measure_start_positions(name: str, n: int) -> dict:
    from mset_env.sim.geometry import start_positions

    mission = build_mission(name)
    before = rss_mb()
    start = time.perf_counter()
    try:
        result = f"{len(start_positions(mission, n, RADIUS_M)):,} placed"
    except ValueError as exc:
        result = f"ValueError: {exc}"
    return {"seconds": time.perf_counter() - start, "rss_before_mb": before, "peak_rss_mb": rss_mb(),
            "result": result}


def measure_env_reset(name: str, n: int) -> dict:
    """One ``reset`` of the PettingZoo env with ``n`` drones (building the env is not timed)."""
    try:
        from mset_env import parallel_env
    except ImportError as exc:
        return {"skipped": f"mset_env.parallel_env cannot be imported ({exc})"}
    mission = build_mission(name)
    before = rss_mb()
    env = parallel_env(mission, n_drones=n)
    t = time.perf_counter()
    env.reset(seed=0)
    seconds = time.perf_counter() - t
    return {"seconds": seconds, "rss_before_mb": before, "peak_rss_mb": rss_mb(),
            "result": f"{len(env.agents):,} agents"}


CHILD_CASES = {
    "load": lambda rows: measure_load(int(rows)),
    "start": lambda name, n: measure_start_positions(name, int(n)),
    "reset": lambda name, n: measure_env_reset(name, int(n)),
}


# ----------------------------------------------------------------------------- the parent


def run_child(timeout_s: float, *case: str) -> dict:
    cmd = [sys.executable, __file__, "--child", *case]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"skipped": f"timed out after {timeout_s:g} s"}
    if done.returncode != 0:
        return {"skipped": "failed: " + (done.stderr.strip().splitlines() or ["no output"])[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def row(label: str, r: dict) -> str:
    if "skipped" in r:
        return f"| {label} | - | - | - | skipped: {r['skipped']} |"
    return (f"| {label} | {r['seconds']:.3f} | {r['peak_rss_mb']:,.0f} | {r['rss_before_mb']:,.0f} | "
            f"{r['result']} |")


def main() -> None:
    args = parse_args()
    if args.child:
        kind, *rest = args.child
        print(json.dumps(CHILD_CASES[kind](*rest)))
        return

    # Which arena each drone count goes to: grid10x10 when it can hold them at all.
    small = build_mission(SMALL)
    bound = packing_bound(small)
    xmin, ymin, xmax, ymax = small.arena
    print(f"Drones of radius {RADIUS_M} m, {SPACING_M} m apart. {SMALL}: {xmax - xmin:g} x "
          f"{ymax - ymin:g} m arena, {small.n_bases} bases, room for at most {bound:,} drones.")
    placements, too_many = [], []
    for n in args.drones:
        if n <= bound:
            placements.append((SMALL, n))
        else:
            print(f"{n:,} drones cannot fit in {SMALL}'s arena; they are placed on {LARGE} "
                  f"(room for at most {packing_bound(build_mission(LARGE)):,}).")
            too_many.append(n)
            placements.append((LARGE, n))
    print()

    print("| case | wall time (s) | peak RSS (MB) | RSS before (MB) | result |")
    print("|---|---|---|---|---|")
    print(row(f"load_mset_csv, {args.rows:,} rows", run_child(args.timeout, "load", str(args.rows))),
          flush=True)
    for n in too_many:
        print(row(f"start_positions, {n:,} drones on {SMALL} (no room)",
                  run_child(args.timeout, "start", SMALL, str(n))), flush=True)
    for name, n in placements:
        print(row(f"start_positions, {n:,} drones on {name}", run_child(args.timeout, "start", name, str(n))),
              flush=True)
    # A full env reset builds the world (one pymunk body per drone): slow at these sizes for now.
    for name, n in placements:
        print(row(f"env reset, {n:,} drones on {name}", run_child(args.timeout, "reset", name, str(n))),
              flush=True)


if __name__ == "__main__":
    main()
