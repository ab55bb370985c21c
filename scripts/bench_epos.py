"""I-EPOS wall time and peak memory for growing numbers of agents.

    python scripts/bench_epos.py [--sizes 100 1000 10000 100000] [--plans 16] [--dims 100]
                                 [--iterations 40] [--cost rss]

Each size runs in its own process (so the peak resident memory is that size's), on random plans
in [0, 1) and a random target, seeded. The time covers ``solve`` only, not making the plans; the
figure is the best of ``--repeats`` runs (one run for the largest size).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def one(n: int, p: int, d: int, iterations: int, cost: str, repeats: int) -> dict:
    import numpy as np

    from mset_env.baselines.epos import solve

    rng = np.random.default_rng(0)
    plans = rng.random((n, p, d))
    target = rng.random(d)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = solve(plans, target, cost=cost, iterations=iterations)
        times.append(time.perf_counter() - start)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"agents": n, "seconds": min(times), "peak_rss_mb": peak_mb,
            "input_mb": plans.nbytes / 2**20, "final_cost": float(result.global_cost[0, -1]),
            "first_cost": float(result.global_cost[0, 0])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000, 100000])
    parser.add_argument("--plans", type=int, default=16)
    parser.add_argument("--dims", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--cost", default="rss")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        repeats = 1 if args.one >= 100000 else args.repeats
        print(json.dumps(one(args.one, args.plans, args.dims, args.iterations, args.cost, repeats)))
        return
    print(f"I-EPOS, {args.plans} plans x {args.dims} dims, {args.iterations} iterations, cost {args.cost}\n")
    print("| agents | wall time (s) | peak memory (MB) | plans in memory (MB) | global cost: iteration 0 -> last |")
    print("|---|---|---|---|---|")
    for n in args.sizes:
        cmd = [sys.executable, __file__, "--one", str(n), "--plans", str(args.plans), "--dims",
               str(args.dims), "--iterations", str(args.iterations), "--cost", args.cost,
               "--repeats", str(args.repeats)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"| {n:,} | {r['seconds']:.3f} | {r['peak_rss_mb']:,.0f} | {r['input_mb']:,.0f} | "
              f"{r['first_cost']:.4g} -> {r['final_cost']:.4g} |", flush=True)


if __name__ == "__main__":
    main()
