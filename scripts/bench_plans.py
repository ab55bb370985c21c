"""Plan generation time at growing sizes, the plan cache, and the tour heuristic's quality.

    python scripts/bench_plans.py [--repeats 3] [--before] [--quality] [--cases 200]

Cases, with the methods' defaults (16 plans per drone, up to all M cells in a plan, seed 0):

- ``testbed``: the lab's 6 cells, 4 drones (every tour exact);
- ``8x8-1m``: an 8x8 grid with cells 1 m apart and 16 bases (the geometry of M-SET's random
  maps), 16 drones;
- ``10x10``: ``grid10x10-traffic`` of the benchmark's large preset (0.5 m cells, 4 bases), 64 drones;
- ``10x10-1m``: the same field with 1 m cells and 16 bases, 64 drones: long routes, most of them
  cut to fit the battery, one cell at a time, each cut toured again.

Times are medians of ``--repeats`` calls of ``generate_plans``, wall and CPU seconds (the two
shared cores make wall times noisy: the load average is printed). ``--before`` also times, once,
the implementation this one replaced (:func:`previous_tour`: the same tours, its 2-opt in plain
Python recomputing whole tour lengths) on the cases it finishes in about a minute, and checks that
the plans are bit-identical (on the 10x10 cases it would take tens of minutes). The cache line
times a first and a second ``cached_plans`` call.

``--quality`` compares ``heuristic_tour`` with the shortest tour (Held-Karp, :func:`shortest_length`)
on ``--cases`` random cases per size of 5 to 12 points: uniform points in an 8 x 8 m square from a
start on its edge, and cells of an 8x8 grid with 1 m spacing from a start on the border ring.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

import mset_env
from mset_env.baselines.plans import (cached_plans, clear_plan_cache, exact_tour, generate_plans, heuristic_tour,
                                      plan_cache_info, route_length)

CASES = {  # name: (mission, drones, time the previous implementation too)
    "testbed": (lambda: mset_env.testbed(seed=0), 4, True),
    "8x8-1m": (lambda: mset_env.grid(8, 8, "random", cell_size_m=1.0, n_bases=16), 16, True),
    "10x10": (lambda: mset_env.grid(10, 10, "traffic"), 64, False),
    "10x10-1m": (lambda: mset_env.grid(10, 10, "traffic", cell_size_m=1.0, n_bases=16), 64, False),
}


def previous_tour(start: np.ndarray, points: np.ndarray) -> list[int]:
    """Tours as plan generation computed them before :func:`heuristic_tour`: exact up to 7 points,
    else nearest neighbour plus a 2-opt that builds every candidate order and sums its whole length
    in Python (the same tours, about 100 times slower)."""
    k = len(points)
    if k <= 7:
        return exact_tour(start, points)
    nodes = np.vstack([start, points])
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    order, left, here = [], set(range(1, k + 1)), 0
    while left:
        here = min(left, key=lambda j: dist[here, j])
        order.append(here)
        left.remove(here)

    def closed(o):
        return dist[0, o[0]] + dist[o[-1], 0] + sum(dist[a, b] for a, b in zip(o, o[1:]))

    improved = True
    while improved:
        improved = False
        for a in range(len(order) - 1):
            for b in range(a + 1, len(order)):
                cand = order[:a] + order[a:b + 1][::-1] + order[b + 1:]
                if closed(cand) < closed(order) - 1e-12:
                    order, improved = cand, True
    return [j - 1 for j in order]


def shortest_length(start: np.ndarray, points: np.ndarray) -> float:
    """Length of the shortest closed tour (Held-Karp dynamic programme over subsets, k <= ~14)."""
    nodes = np.vstack([start, points])
    dist = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    k = len(points)
    legs = dist[1:, 1:]
    best = np.full((1 << k, k), np.inf)  # best[S, j]: shortest path 0 -> all of S, ending at j in S
    best[1 << np.arange(k), np.arange(k)] = dist[0, 1:]
    bits = 1 << np.arange(k)
    for s in range(1, 1 << k):
        ends = np.flatnonzero(s & bits)
        if len(ends) > 1:
            best[s, ends] = (best[s ^ bits[ends]] + legs[:, ends].T).min(axis=1)
    return float((best[-1] + dist[1:, 0]).min())


def timed(fn, repeats: int):
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus), result


def same_plans(a, b) -> bool:
    return (a.plans.tobytes() == b.plans.tobytes() and a.costs.tobytes() == b.costs.tobytes()
            and a.routes == b.routes)


def bench_generation(repeats: int, before: bool) -> None:
    print("| case | drones | cells | routes over 7 cells | wall (s) | CPU (s) |"
          + (" before: wall (s) | identical |" if before else ""))
    print("|---|---|---|---|---|---|" + ("---|---|" if before else ""))
    for name, (make, n, old_too) in CASES.items():
        mission = make()
        wall, cpu, plans = timed(lambda: generate_plans(mission, n), repeats)
        long_routes = sum(len(r.cells) > 7 for drone in plans.routes for r in drone)
        row = f"| {name} | {n} | {mission.n_cells} | {long_routes} | {wall:.3f} | {cpu:.3f} |"
        if before:
            if old_too:
                old_wall, _, old = timed(lambda: generate_plans(mission, n, tour=previous_tour), 1)
                row += f" {old_wall:.2f} | {same_plans(old, plans)} |"
            else:
                row += " (too slow) | |"
        print(row, flush=True)
    mission, n, _ = CASES["8x8-1m"]
    mission = mission()
    clear_plan_cache()
    first, _, _ = timed(lambda: cached_plans(mission, n), 1)
    again, _, _ = timed(lambda: cached_plans(mission, n), 1)
    print(f"\ncached_plans on 8x8-1m: first call {first:.3f} s, second {again * 1e3:.2f} ms; {plan_cache_info()}")


def bench_quality(cases: int) -> None:
    rng = np.random.default_rng(0)
    grid = np.array([(i, j) for i in range(8) for j in range(8)], dtype=np.float64)
    print(f"\nheuristic_tour / shortest tour, {cases} random cases per row\n")
    print("| points | layout | mean | 95th percentile | max | optimal |")
    print("|---|---|---|---|---|---|")
    for k in range(5, 13):
        for layout in ("uniform", "grid"):
            ratios = []
            for _ in range(cases):
                if layout == "uniform":
                    points, start = rng.uniform(0, 8, size=(k, 2)), np.array([0.0, rng.uniform(0, 8)])
                else:
                    points = grid[rng.choice(len(grid), size=k, replace=False)]
                    start = np.array([-1.0, rng.uniform(-1, 8)])
                best = shortest_length(start, points)
                if k <= 8:  # the two exact methods agree
                    assert abs(route_length(start, points[exact_tour(start, points)]) - best) < 1e-9
                ratios.append(route_length(start, points[heuristic_tour(start, points)]) / best)
            r = np.asarray(ratios)
            print(f"| {k} | {layout} | {r.mean():.4f} | {np.percentile(r, 95):.4f} | {r.max():.4f} | "
                  f"{np.mean(r < 1 + 1e-9):.0%} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--before", action="store_true", help="also time the previous implementation")
    parser.add_argument("--quality", action="store_true", help="compare the heuristic tour with the shortest one")
    parser.add_argument("--cases", type=int, default=200, help="random cases per size for --quality")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    bench_generation(args.repeats, args.before)
    if args.quality:
        bench_quality(args.cases)
    print(f"\nload average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
