"""Drone decisions per second of PPO training: the SuperSuit vector env against the native one.

    python scripts/bench_train.py [--timesteps 60000] [--repeats 2] [--worlds 4 16 32 64] [--workers 1 2]

Trains the recipe's PPO (its n_steps, batch size, epochs, learning rate, gamma, entropy bonus, one
torch thread) in the recipe's env (testbed, waypoint actions held for 10 world steps, 60
decisions, 2, 3 and 4 drones) for a fixed number of timesteps on (a) the SuperSuit vector env
(one PettingZoo env per drone count, 9 slots) and (b) the native slot vector env with each
number of worlds per drone count in ``--worlds`` and each number of worker processes in
``--workers`` (the env's worlds of each drone count sharded over them; the policy update stays
serial in this process), the runs interleaved, ``--repeats`` times.
n_steps stays the recipe's, so a rollout holds ``n_steps x slots`` decisions and grows with the
worlds.

A figure is the timesteps trained (whole rollouts, so at least ``--timesteps``) over the wall
seconds of ``model.learn``: rollouts and updates. As the machine's speed drifts, each run is
compared with the SuperSuit run of its repeat, and the median of these ratios is reported. The
script ends with the number of worlds to use (one worker): the fewest within ``TOLERANCE`` of the
fastest, and what the workers bring at each number of worlds.
On a shared 2-core machine the figures move by 10-20 % from run to run.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from functools import partial

import torch

from mset_env.train.sb3 import RECIPE, SB3Config, make_ppo, make_supersuit_vec_env, make_vec_env

TIMESTEPS = 60_000
REPEATS = 2
WORLDS_PER_SIZE = (4, 16, 32, 64)
WORKERS = (1, 2)
TOLERANCE = 0.05  # settings within 5 % of the fastest count as fast
TARGET_RATIO = 2.5


def decisions_per_second(make_env, config: SB3Config) -> tuple[float, int, int]:
    """Train PPO on ``make_env(config)``: (timesteps per second of ``learn``, slots, rollout size)."""
    env = make_env(config)
    model = make_ppo(config, env)
    start = time.perf_counter()
    model.learn(total_timesteps=config.timesteps)
    seconds = time.perf_counter() - start
    env.close()
    return model.num_timesteps / seconds, env.num_envs, config.n_steps * env.num_envs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=TIMESTEPS)
    parser.add_argument("--repeats", type=int, default=REPEATS)
    parser.add_argument("--worlds", type=int, nargs="+", default=list(WORLDS_PER_SIZE),
                        help="worlds per drone count of the native vector env")
    parser.add_argument("--workers", type=int, nargs="+", default=list(WORKERS),
                        help="worker processes of the native vector env (1: in this process)")
    args = parser.parse_args()
    torch.set_num_threads(RECIPE.torch_threads)

    config = dataclasses.replace(RECIPE, timesteps=args.timesteps)
    settings = {"supersuit": (make_supersuit_vec_env, dataclasses.replace(config, n_envs=1))}
    for w in args.worlds:
        for p in args.workers:
            name = f"native, {w} worlds" + (f", {p} workers" if p > 1 else "")
            settings[name] = (partial(make_vec_env, num_workers=p), dataclasses.replace(config, worlds_per_size=w))
    print(f"PPO as the recipe (n_steps {config.n_steps}, batch {config.batch_size}, {config.n_epochs} epochs, "
          f"{config.torch_threads} torch thread), {config.timesteps} timesteps per run, drones {config.n_drones}\n")
    print("| run | env | slots | rollout (decisions) | decisions/s | ratio to SuperSuit |")
    print("|---|---|---|---|---|---|")
    speeds: dict[str, list[float]] = {name: [] for name in settings}
    ratios: dict[str, list[float]] = {name: [] for name in settings}
    shape: dict[str, tuple[int, int]] = {}
    for repeat in range(args.repeats):
        for name, (make_env, cfg) in settings.items():
            speed, slots, rollout = decisions_per_second(make_env, cfg)
            speeds[name].append(speed)
            ratios[name].append(speed / speeds["supersuit"][-1])  # against the SuperSuit run of this repeat
            shape[name] = (slots, rollout)
            print(f"| {repeat + 1} | {name} | {slots} | {rollout:,} | {speed:,.0f} | {ratios[name][-1]:.2f}x |",
                  flush=True)

    ratio = {name: statistics.median(r) for name, r in ratios.items()}
    print("\n| env | slots | rollout (decisions) | median decisions/s | median ratio to SuperSuit |")
    print("|---|---|---|---|---|")
    for name in settings:
        slots, rollout = shape[name]
        print(f"| {name} | {slots} | {rollout:,} | {statistics.median(speeds[name]):,.0f} | {ratio[name]:.2f}x |")
    native = {w: ratio[f"native, {w} worlds"] for w in args.worlds if f"native, {w} worlds" in ratio}
    if native:
        fastest = max(native.values())
        chosen = min(w for w, r in native.items() if r >= (1 - TOLERANCE) * fastest)
        met = "met" if native[chosen] >= TARGET_RATIO else "not met"
        print(f"\nworlds per drone count: {chosen} (the fewest within {TOLERANCE:.0%} of the fastest); "
              f"ratio {native[chosen]:.2f}x, target {TARGET_RATIO}x: {met}")
    for p in (p for p in args.workers if p > 1):
        gains = [f"{w} worlds {ratio[f'native, {w} worlds, {p} workers'] / native[w]:.2f}x"
                 for w in args.worlds if w in native]
        print(f"{p} workers against 1 (median ratios): " + ", ".join(gains))


if __name__ == "__main__":
    main()
