"""MAPPO against IPPO with BenchMARL on an mset task: speed and what a short run learns.

    python scripts/bench_benchmarl.py [--task testbed] [--frames 300000] [--algorithms mappo ippo]
                                      [--seeds 0] [--worlds 60] [--epochs 45] [--out bench-benchmarl]

Needs the benchmarl extra (its own environment; docs/training.md, "Training with BenchMARL"). Each
(algorithm, seed) trains BenchMARL's algorithm with its own yaml defaults (MLP 256x256 actor and
critic, 6,000 frames per iteration, ``--epochs`` passes over them (BenchMARL's default 45) in
minibatches of 400, lr 5e-5) on ``--worlds`` worlds of the task's
batched TorchRL env, for ``--frames`` frames (one frame is one world's decision: N drone
decisions), waypoint actions, one torch thread, no evaluation rollouts. It prints, per run, the
wall time (and its collection and update parts), frames and drone decisions per second
(collection and updates together), and the mean
mismatch, risk ratio and completion of the episodes that ended in the first and the last tenth
of the run (BenchMARL's ``mset/...`` logs), then the mean per algorithm.

Each run's actor is exported as ``<out>/<algorithm>-<task>-seed<s>-epochs<e>/model.npz``, a
weights-only model to judge on held-out maps (``mset bench --methods <model> epos-pf --drones 4
--maps 1000-1039``).

MAPPO's critic sees the swarm's ``state()`` (every drone, every cell, each drone's command); IPPO's
each drone's own observation. Both act from the drone's own observation.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
import warnings
from pathlib import Path


def scalar(folder: Path, name: str) -> list[float]:
    paths = list(folder.rglob(f"scalars/{name}.csv"))
    if not paths:
        return []
    return [float(row[1]) for row in csv.reader(paths[0].open())]


def tenths(values: list[float]) -> tuple[float, float]:
    k = max(1, len(values) // 10)
    return statistics.fmean(values[:k]), statistics.fmean(values[-k:])


def run(algorithm: str, task_name: str, frames: int, seed: int, worlds: int, epochs: int, out: Path) -> dict:
    import torch
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    from mset_env.train.benchmarl_task import MsetTask

    torch.set_num_threads(1)
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = frames
    config.on_policy_n_envs_per_worker = worlds
    config.on_policy_n_minibatch_iters = epochs
    config.evaluation = False
    config.render = False
    config.loggers = ["csv"]
    config.prefer_continuous_actions = False
    config.checkpoint_at_end = True
    folder = out / f"{algorithm}-{task_name}-seed{seed}-epochs{epochs}"
    folder.mkdir(parents=True, exist_ok=True)
    config.save_folder = str(folder)
    task = getattr(MsetTask, task_name.upper()).get_from_yaml()
    algo = {"mappo": MappoConfig, "ippo": IppoConfig}[algorithm].get_from_yaml()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        experiment = Experiment(task=task, algorithm_config=algo, model_config=MlpConfig.get_from_yaml(),
                                critic_model_config=MlpConfig.get_from_yaml(), seed=seed, config=config)
        start = time.perf_counter()
        experiment.run()
    seconds = time.perf_counter() - start
    from mset_env.train.benchmarl_task import export_benchmarl

    model = export_benchmarl(experiment, folder / "model")  # for mset bench to judge on held-out maps
    print(f"{algorithm} seed {seed}: weights-only model in {model}")
    n = task.config["n_drones"]
    row = {"algorithm": algorithm, "seed": seed, "seconds": seconds, "frames": experiment.total_frames,
           "frames_per_s": experiment.total_frames / seconds, "decisions_per_s": experiment.total_frames * n / seconds}
    row["collection_s"] = sum(scalar(folder, "timers_collection_time"))
    row["training_s"] = sum(scalar(folder, "timers_training_time"))
    for key in ("mismatch_pct", "risk_ratio", "completed"):
        values = scalar(folder, f"mset_{key}")
        row[key] = tenths(values) if values else (float("nan"), float("nan"))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="testbed", choices=["testbed", "swarm"])
    parser.add_argument("--frames", type=int, default=300_000)
    parser.add_argument("--algorithms", nargs="+", default=["mappo", "ippo"], choices=["mappo", "ippo"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--worlds", type=int, default=60, help="worlds of the training env (default 60)")
    parser.add_argument("--epochs", type=int, default=45, help="passes over each iteration's frames (default 45)")
    parser.add_argument("--out", type=Path, default=Path("bench-benchmarl"))
    args = parser.parse_args()
    rows = [run(a, args.task, args.frames, s, args.worlds, args.epochs, args.out)
            for s in args.seeds for a in args.algorithms]
    print("| algorithm | seed | minutes (collection + updates) | frames/s | drone decisions/s "
          "| mismatch % first -> last tenth | risk ratio | completed |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['algorithm']} | {r['seed']} | {r['seconds'] / 60:.1f} ({r['collection_s'] / 60:.1f} + "
              f"{r['training_s'] / 60:.1f}) | {r['frames_per_s']:,.0f} | "
              f"{r['decisions_per_s']:,.0f} | {r['mismatch_pct'][0]:.1f} -> {r['mismatch_pct'][1]:.1f} | "
              f"{r['risk_ratio'][0]:.4f} -> {r['risk_ratio'][1]:.4f} | "
              f"{r['completed'][0]:.0%} -> {r['completed'][1]:.0%} |")


if __name__ == "__main__":
    main()
