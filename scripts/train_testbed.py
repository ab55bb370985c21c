"""Train PPO on the whole testbed mission with the recipe, then judge it beside the paper's methods.

    python scripts/train_testbed.py [--out mset-train-testbed] [--timesteps 3000000] [--ship]

Trains :data:`mset_env.train.sb3.RECIPE` (testbed maps of mission seeds 0..999 only, 1 to 4 drones,
the whole mission: take off, sense, return and land within the battery) and writes the model
(``model.npz`` + ``model.json``, weights-only; ``logs/progress.csv``), the learning curve
(``learning-curve.png``: mean episode return and mission mismatch of the training rollouts against
timesteps and minutes) and the judgement: ``mset bench`` of EPOS, EPOS-CA, EPOS-PF, Greedy-PF, the
trained model and ``random`` with 1 to 4 drones on maps ``--maps`` (default 1000-1039, never trained
on), each method in its own action mode and decision period, into ``bench/`` (``summary.md``,
``figure-testbed.png``), and prints the means per method and N. ``--ship`` also copies the model
into the package as ``ppo-testbed`` (``mset_env/trained/``): the shipped model is this script's
output with the default arguments.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

JUDGED = ("epos", "epos-ca", "epos-pf", "greedy-pf")


def learning_curve(progress_csv: Path, png: Path, title: str = "PPO on the testbed") -> Path:
    """Two panels against timesteps (minutes on the top axis): mean episode return per drone slot,
    and the mean mismatch % of the missions that ended in each rollout."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with progress_csv.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("rollout/ep_rew_mean")]
    steps = np.array([float(r["time/total_timesteps"]) for r in rows])
    minutes = np.array([float(r["time/time_elapsed"]) for r in rows]) / 60
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    for ax, key, label in ((axes[0], "rollout/ep_rew_mean", "mean episode return (per drone)"),
                           (axes[1], "rollout/mismatch_pct", "mismatch % of the missions ended")):
        values = np.array([float(r[key]) if r.get(key) else np.nan for r in rows])
        have = ~np.isnan(values)  # rollouts in which no mission ended log no mismatch
        ax.plot(steps[have], values[have], color="tab:blue", marker=".", markersize=3)
        ax.set_xlabel("timesteps (drone decisions)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        top = ax.secondary_xaxis("top", functions=(lambda s: np.interp(s, steps, minutes),
                                                   lambda m: np.interp(m, minutes, steps)))
        top.set_xlabel("minutes of training")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def judgement_table(rows: list[dict], methods: list[str], counts) -> str:
    """Means per method and N of what the judgement asks: completion, contact-free missions,
    mismatch, risk ratio, contacts, energy, duration."""
    lines = ["| method | N | runs | completed | contact-free | mismatch % | risk ratio | contacts | energy (J) | "
             "duration (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for method in methods:
        for n in counts:
            rs = [r for r in rows if r["method"] == method and int(r["n_drones"]) == n]
            if not rs:
                continue

            def mean(key):
                return float(np.mean([float(r[key]) for r in rs]))

            lines.append(f"| {method} | {n} | {len(rs)} | {mean('completed'):.0%} | "
                         f"{np.mean([float(r['contacts']) == 0 for r in rs]):.0%} | {mean('mismatch_pct'):.1f} | "
                         f"{mean('risk_ratio'):.4f} | {mean('contacts'):.2f} | {mean('energy_j'):.0f} | "
                         f"{mean('duration_s'):.1f} |")
    return "\n".join(lines)


def main() -> None:
    from mset_env import bench
    from mset_env.policies.models import SHIPPED, model_paths
    from mset_env.train.sb3 import RECIPE, train

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("mset-train-testbed"))
    parser.add_argument("--timesteps", type=int, default=RECIPE.timesteps)
    parser.add_argument("--seed", type=int, default=RECIPE.seed)
    parser.add_argument("--maps", default="1000-1039", help="the judged maps (mission seeds; never trained on)")
    parser.add_argument("--workers", type=int, default=None, help="processes of the judgement (default: all cores)")
    parser.add_argument("--ship", action="store_true", help="copy the model into the package as ppo-testbed")
    parser.add_argument("--judge-only", action="store_true", help="skip training: judge the model in --out")
    args = parser.parse_args()

    config = dataclasses.replace(RECIPE, timesteps=args.timesteps, seed=args.seed)
    model = args.out / "model.npz"
    if not args.judge_only:
        start = time.perf_counter()
        model = train(config, args.out)
        minutes = (time.perf_counter() - start) / 60
        print(f"trained {config.timesteps} timesteps in {minutes:.1f} min -> {model}")
        counts = (config.n_drones,) if isinstance(config.n_drones, int) else tuple(config.n_drones)
        png = learning_curve(args.out / "logs" / "progress.csv", args.out / "learning-curve.png",
                             f"PPO on the whole testbed mission ({'/'.join(map(str, counts))} drones)")
        print(f"learning curve in {png}")
    if args.ship:
        for source, target in zip(model_paths(model), model_paths(SHIPPED / "ppo-testbed.npz")):
            shutil.copyfile(source, target)
        print(f"shipped as ppo-testbed in {SHIPPED}")

    counts = (config.n_drones,) if isinstance(config.n_drones, int) else tuple(config.n_drones)
    methods = [*JUDGED, str(model), "random"]
    sweep = bench.SweepConfig(methods=tuple(methods), drones=counts, maps=bench.parse_maps(args.maps),
                              missions=(config.mission,))
    bench.check_config(sweep)
    start = time.perf_counter()
    rows = bench.sweep(sweep, args.out / "bench", workers=args.workers, report=True)
    print(f"judged {len(rows)} runs in {(time.perf_counter() - start) / 60:.1f} min -> {args.out / 'bench'}")
    table = judgement_table(rows, methods, counts)
    (args.out / "judgement.md").write_text(table + "\n")
    print(table)
    print(json.dumps({"maps": args.maps, "trained_on_mission_seeds": list(config.mission_seeds or ())}))


if __name__ == "__main__":
    main()
