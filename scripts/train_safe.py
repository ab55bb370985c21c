"""Train the safe testbed recipe (or the swarm-scale one) with several seeds, then judge the seeds beside EPOS-PF.

    python scripts/train_safe.py [--recipe safe|swarm] [--out DIR] [--seeds 0 1 2] [--parallel 2] [--ship]

Trains :data:`mset_env.train.sb3.SAFE_RECIPE` (the testbed recipe as PPO-Lagrangian: the mean
episode cost per drone kept at most 0.002) once per seed, into ``<out>/seed-<s>`` (``--parallel P``
trains P seeds at a time, one process each; each run is the same whichever way it is scheduled),
then flies EPOS-PF and every seed's model with 1 to 4 drones on the maps ``--maps`` (default
1000-1039, never trained on) into ``<out>/bench`` and prints, per N, the means with 95 % intervals
across seeds and maps (``mset bench``'s two-level bootstrap), EPOS-PF's means beside them, and
whether each bar of the safe recipe holds: every seed completes every mission with no contact; the
mean risk ratio at most 0.002 with risk events in at most 10 % of missions; the mean mismatch at most
0.8x EPOS-PF's. ``--ship`` copies seed 0's model into the package as ``ppo-testbed-safe``.

``--recipe swarm`` trains :data:`mset_env.train.sb3.SWARM_RECIPE` (the size-free observation; the
testbed with 1-4 drones and M-SET's random maps of 2x3 to 4x4 cells with up to 16) and judges it on
``mset-random3x3`` maps 1000-1019 with 16 drones, beside EPOS-PF (its bars: at least 95 % of missions
completed, 0 contacts in at least 90 %, the mean mismatch at most EPOS-PF's, the mean risk ratio at
most 0.01), and on the testbed with 1 to 4 drones on maps 1000-1039; ``--ship`` copies seed 0's
model as ``ppo-swarm``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def recipe(name: str):
    from mset_env.train.sb3 import SAFE_RECIPE, SWARM_RECIPE

    return {"safe": SAFE_RECIPE, "swarm": SWARM_RECIPE}[name]


def train_one(out: Path, seed: int, timesteps: int, name: str) -> None:
    """One seed, with a held-out evaluation every 1,000,000 timesteps (it does not change the model)
    and progress lines on stderr."""
    from mset_env.train.sb3 import train

    config = dataclasses.replace(recipe(name), seed=seed, timesteps=timesteps, eval_every=1_000_000)
    train(config, out / f"seed-{seed}", progress=True)


def swarm_gates(rows: list[dict], folder: str) -> list[str]:
    """The bars of the swarm-scale model on mset-random3x3 with 16 drones."""
    ours = [r for r in rows if r["method"].startswith(folder) and r["mission"] == "mset-random3x3"]
    planner = [r for r in rows if r["method"] == "epos-pf" and r["mission"] == "mset-random3x3"]
    completed = float(np.mean([r["completed"] for r in ours]))
    clean = float(np.mean([r["contacts"] == 0 for r in ours]))
    mismatch = float(np.mean([r["mismatch_pct"] for r in ours]))
    theirs = float(np.mean([r["mismatch_pct"] for r in planner]))
    risk = float(np.mean([r["risk_ratio"] for r in ours]))
    return [f"{'ok' if ok else 'MISSED'}: {text}" for ok, text in (
        (completed >= 0.95, f"missions completed {completed:.0%} >= 95% ({len(ours)} missions)"),
        (clean >= 0.90, f"contact-free missions {clean:.0%} >= 90%"),
        (mismatch <= theirs, f"mean mismatch {mismatch:.1f} <= EPOS-PF's {theirs:.1f}"),
        (risk <= 0.01, f"mean risk ratio {risk:.4f} <= 0.01 (EPOS-PF "
                       f"{np.mean([r['risk_ratio'] for r in planner]):.4f})"))]


def gates(rows: list[dict], counts, folder: str) -> list[str]:
    """The bars of the safe recipe, each line ``ok``/``MISSED`` with its numbers."""
    lines = []
    for n in counts:
        ours = [r for r in rows if r["method"].startswith(folder) and int(r["n_drones"]) == n]
        planner = [r for r in rows if r["method"] == "epos-pf" and int(r["n_drones"]) == n]
        clean = all(r["completed"] and r["contacts"] == 0 for r in ours)
        risk = float(np.mean([r["risk_ratio"] for r in ours]))
        events = float(np.mean([r["risk_events_total"] > 0 for r in ours]))
        mismatch = float(np.mean([r["mismatch_pct"] for r in ours]))
        theirs = float(np.mean([r["mismatch_pct"] for r in planner]))
        for ok, text in ((clean, f"every mission completed with 0 contacts ({len(ours)} missions)"),
                         (risk <= 0.002, f"mean risk ratio {risk:.4f} <= 0.002 (EPOS-PF "
                                         f"{np.mean([r['risk_ratio'] for r in planner]):.4f})"),
                         (events <= 0.10, f"missions with risk events {events:.1%} <= 10%"),
                         (mismatch <= 0.8 * theirs, f"mean mismatch {mismatch:.1f} <= 0.8 x EPOS-PF's {theirs:.1f}")):
            lines.append(f"N = {n}: {'ok' if ok else 'MISSED'}: {text}")
    return lines


def main() -> None:
    from mset_env import bench
    from mset_env.policies.models import SHIPPED, model_paths
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recipe", choices=["safe", "swarm"], default="safe")
    parser.add_argument("--out", type=Path, default=None, help="default: mset-train-<recipe>")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--parallel", type=int, default=1, help="seeds trained at a time (one process each)")
    parser.add_argument("--maps", default="1000-1039", help="the judged maps (mission seeds; never trained on)")
    parser.add_argument("--workers", type=int, default=None, help="processes of the judgement (default: all cores)")
    parser.add_argument("--judge-only", action="store_true", help="skip training: judge the seeds in --out")
    parser.add_argument("--ship", action="store_true", help="copy seed 0's model into the package as ppo-testbed-safe")
    parser.add_argument("--train-one", type=int, default=None, help=argparse.SUPPRESS)  # a child process
    args = parser.parse_args()
    config = recipe(args.recipe)
    args.out = args.out or Path(f"mset-train-{args.recipe}")
    args.timesteps = args.timesteps or config.timesteps
    if args.train_one is not None:
        train_one(args.out, args.train_one, args.timesteps, args.recipe)
        return

    if not args.judge_only:
        start = time.perf_counter()
        pending = list(args.seeds)
        running: list[tuple[int, subprocess.Popen, float]] = []
        while pending or running:
            while pending and len(running) < max(1, args.parallel):
                seed = pending.pop(0)
                cmd = [sys.executable, __file__, "--recipe", args.recipe, "--out", str(args.out),
                       "--timesteps", str(args.timesteps), "--train-one", str(seed)]
                args.out.mkdir(parents=True, exist_ok=True)
                log = (args.out / f"seed-{seed}.log").open("w")  # each seed's progress lines
                running.append((seed, subprocess.Popen(cmd, stderr=log, stdout=log), time.perf_counter()))
            seed, proc, began = running.pop(0)
            if proc.wait() != 0:
                raise SystemExit(f"training seed {seed} failed (exit code {proc.returncode})")
            print(f"seed {seed}: {(time.perf_counter() - began) / 60:.1f} min")
        print(f"trained {len(args.seeds)} seeds in {(time.perf_counter() - start) / 60:.1f} min")
    if args.ship:
        name = {"safe": "ppo-testbed-safe", "swarm": "ppo-swarm"}[args.recipe]
        model = args.out / "seed-0" / "model.npz"
        for source, target in zip(model_paths(model), model_paths(SHIPPED / f"{name}.npz")):
            shutil.copyfile(source, target)
        print(f"shipped seed 0 as {name} in {SHIPPED}")

    counts = (1, 2, 3, 4)
    models = [str(args.out / f"seed-{s}" / "model.npz") for s in args.seeds]
    sweep = bench.SweepConfig(methods=("epos-pf", *models), drones=counts, maps=bench.parse_maps(args.maps),
                              missions=("testbed",))
    bench.check_config(sweep)
    start = time.perf_counter()
    rows = bench.sweep(sweep, args.out / "bench", workers=args.workers, report=True)
    if args.recipe == "swarm":
        scale = bench.SweepConfig(methods=("epos-pf", *models), drones=(16,), maps=bench.parse_maps("1000-1019"),
                                  missions=("mset-random3x3",))
        bench.check_config(scale)
        rows += bench.sweep(scale, args.out / "bench-3x3-16", workers=args.workers, report=True)
    print(f"judged {len(rows)} runs in {(time.perf_counter() - start) / 60:.1f} min -> {args.out / 'bench'}")
    table = bench.interval_markdown(rows)
    planner = "\n".join(f"EPOS-PF N = {n}: mismatch {np.mean([r['mismatch_pct'] for r in rs]):.1f} %, risk ratio "
                        f"{np.mean([r['risk_ratio'] for r in rs]):.4f}, risk events in "
                        f"{np.mean([r['risk_events_total'] > 0 for r in rs]):.0%} of missions"
                        for n in counts for rs in [[r for r in rows if r['method'] == 'epos-pf'
                                                    and int(r['n_drones']) == n]])
    checks = gates(rows, counts, str(args.out)) if args.recipe == "safe" else \
        swarm_gates(rows, str(args.out))
    (args.out / "judgement.md").write_text(table + "\n\n" + planner + "\n\n" + "\n".join(checks) + "\n")
    print(table, planner, *checks, sep="\n")
    print(json.dumps({"maps": args.maps, "seeds": args.seeds, "timesteps": args.timesteps}))


if __name__ == "__main__":
    main()
