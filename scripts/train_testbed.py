"""Train PPO on the testbed with the recipe, then judge it against a random policy in the benchmark.

    python scripts/train_testbed.py [--out mset-train-testbed] [--timesteps 150000] [--maps 40]

Writes the model (``model.npz`` + ``model.json``, weights-only; ``logs/progress.csv``), the learning curve
(``learning-curve.png``: mean episode team return of the training rollouts against timesteps and
minutes) and a benchmark folder (``bench/``) with the trained policy and ``random`` flown on the
same seeded maps in the training env (waypoint actions held for 10 world steps, 60 decisions) for
every drone count of the recipe, and prints the comparison (mean and median mismatch and team
return per number of drones).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path

import numpy as np


def learning_curve(progress_csv: Path, png: Path, title: str = "PPO on the testbed") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with progress_csv.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("rollout/ep_rew_mean")]
    steps = np.array([float(r["time/total_timesteps"]) for r in rows])
    ret = np.array([float(r["rollout/ep_rew_mean"]) for r in rows])
    minutes = np.array([float(r["time/time_elapsed"]) for r in rows]) / 60
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    ax.plot(steps, ret, color="tab:blue")
    ax.set_xlabel("timesteps (drone decisions)")
    ax.set_ylabel("mean episode team return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    top = ax.secondary_xaxis("top", functions=(lambda s: np.interp(s, steps, minutes),
                                               lambda m: np.interp(m, minutes, steps)))
    top.set_xlabel("minutes of training")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def main() -> None:
    from mset_env import bench
    from mset_env.train_sb3 import RECIPE, train

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("mset-train-testbed"))
    parser.add_argument("--timesteps", type=int, default=RECIPE.timesteps)
    parser.add_argument("--seed", type=int, default=RECIPE.seed)
    parser.add_argument("--maps", type=int, default=40, help="seeded requirement maps in the comparison")
    args = parser.parse_args()

    config = dataclasses.replace(RECIPE, timesteps=args.timesteps, seed=args.seed)
    start = time.perf_counter()
    model = train(config, args.out)
    minutes = (time.perf_counter() - start) / 60
    print(f"trained {config.timesteps} timesteps in {minutes:.1f} min -> {model}")
    counts = (config.n_drones,) if isinstance(config.n_drones, int) else tuple(config.n_drones)
    png = learning_curve(args.out / "logs" / "progress.csv", args.out / "learning-curve.png",
                         f"PPO on the testbed ({'/'.join(map(str, counts))} drones, waypoint actions)")
    print(f"learning curve in {png}")

    sweep = bench.SweepConfig(methods=(str(model), "random"), drones=counts, maps=tuple(range(args.maps)),
                              missions=(config.mission,), action_mode=config.action_mode,
                              max_cycles=config.max_cycles, env={"action_repeat": config.action_repeat})
    bench.check_config(sweep)
    rows = bench.sweep(sweep, args.out / "bench")
    print(f"\n{'N':>2} {'policy':<8} {'mismatch % mean':>16} {'median':>7} {'team return mean':>17} {'median':>7} "
          f"{'energy J':>9} {'contacts':>9}")
    for n in counts:
        for method, label in ((str(model), "trained"), ("random", "random")):
            rs = [r for r in rows if r["method"] == method and r["n_drones"] == n]
            mis = np.array([r["mismatch_pct"] for r in rs])
            ret = np.array([r["team_return"] for r in rs])
            print(f"{n:>2} {label:<8} {mis.mean():16.1f} {np.median(mis):7.1f} {ret.mean():17.2f} "
                  f"{np.median(ret):7.2f} {np.mean([r['energy_j'] for r in rs]):9.0f} "
                  f"{np.mean([r['contacts'] for r in rs]):9.2f}")


if __name__ == "__main__":
    main()
