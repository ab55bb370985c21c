"""Env-steps per second with random actions: mset-env against mpe2's simple_spread, same N.

    python scripts/bench_env.py [--steps 3000] [--repeats 5] [--sizes 1 4 16 64 256]

Both environments get pre-sampled random actions (a pool of 100 joint actions, reused in turn) so
that only the environments' own work is timed; an episode that ends is reset inside the timed loop.
Each figure is the median of ``--repeats`` timed runs, the two environments alternating. mpe2 is a
benchmark-only dependency (``pip install mpe2``); without it only mset-env is measured.

A second table times the neighbour search alone (pairs within the 1 m query radius) for growing N
at constant density, dense matrix against buckets, to show that it does not grow as N^2.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

import mset_env
from mset_env import spatial

# A map that fits N drones: the lab testbed up to 16, then grids with more bases.
MAPS = {
    1: ("testbed", {}),
    4: ("testbed", {}),
    16: ("testbed", {}),
    64: (lambda: mset_env.grid(10, 10, "traffic", n_bases=16), {}),
    256: (lambda: mset_env.grid(16, 16, "traffic", n_bases=64), {}),
}


def mission_for(n: int):
    key = min((k for k in MAPS if k >= n), default=max(MAPS))
    mission, _ = MAPS[key]
    return mission() if callable(mission) else mission


def steps_per_second(env, pool, steps: int) -> float:
    start = time.perf_counter()
    for k in range(steps):
        env.step(pool[k % len(pool)])
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def mset_setup(n: int, seed: int):
    env = mset_env.parallel_env(mission_for(n), n_drones=n, max_cycles=10**9)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    pool = [{a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.possible_agents} for _ in range(100)]
    return env, pool


def mpe2_setup(n: int, seed: int):
    from mpe2 import simple_spread_v3

    env = simple_spread_v3.parallel_env(N=n, max_cycles=10**9, continuous_actions=True)
    env.reset(seed=seed)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(seed + i)
    pool = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(100)]
    return env, pool


def neighbour_table(sizes, repeats: int) -> list[tuple[int, float, float]]:
    rows = []
    rng = np.random.default_rng(0)
    for n in sizes:
        side = math.sqrt(n) * 0.5  # about four drones per square metre, as on the testbed
        pos = rng.uniform(0, side, (n, 2))
        timings = {}
        for name, fn in (("dense", spatial._dense), ("buckets", spatial._bucketed)):
            if name == "dense" and n > 8192:
                timings[name] = math.nan
                continue
            reps = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn(pos, 1.0)
                reps.append(time.perf_counter() - t)
            timings[name] = statistics.median(reps) * 1e3
        rows.append((n, timings["dense"], timings["buckets"]))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    args = parser.parse_args()
    try:
        import mpe2  # noqa: F401
        have_mpe2 = True
    except ImportError:
        have_mpe2 = False
        print("mpe2 is not installed: measuring mset-env only (pip install mpe2 to compare)")

    print("| N | mset-env steps/s | mpe2 simple_spread steps/s | ratio |")
    print("|---|---|---|---|")
    for n in args.sizes:
        ours_env, ours_pool = mset_setup(n, 0)
        theirs = None
        if have_mpe2:
            their_env, their_pool = mpe2_setup(n, 0)
        ours, mine = [], []
        for _ in range(args.repeats):
            ours.append(steps_per_second(ours_env, ours_pool, args.steps))
            if have_mpe2:
                # mpe2 slows down as N^2; keep its runs to a few seconds at large N.
                k = max(20, min(args.steps, int(args.steps * 16 / max(n, 1) ** 2)))
                mine.append(steps_per_second(their_env, their_pool, k))
        ours_m = statistics.median(ours)
        if have_mpe2:
            theirs = statistics.median(mine)
            print(f"| {n} | {ours_m:,.0f} | {theirs:,.1f} | {ours_m / theirs:.1f}x |", flush=True)
        else:
            print(f"| {n} | {ours_m:,.0f} | - | - |", flush=True)

    print("\nNeighbour search alone (pairs within 1 m, constant density), median ms per call:\n")
    print("| N | dense matrix | buckets |")
    print("|---|---|---|")
    for n, dense, buckets in neighbour_table([256, 1024, 4096, 16384], args.repeats):
        dense_txt = "-" if math.isnan(dense) else f"{dense:.2f}"
        print(f"| {n} | {dense_txt} | {buckets:.2f} |", flush=True)


if __name__ == "__main__":
    main()
