"""Env-steps per second with random actions: mset-env against mpe2, VMAS and JaxMARL, all in one run.

    python scripts/bench_env.py [--repeats 5] [--quick] [--skip-mpe2] [--skip-vmas] [--skip-jaxmarl]

What is measured (SPEC section 8):

1. the single PettingZoo env at N = 1, 4, 16, 64, 256 drones against mpe2's ``simple_spread`` with
   the same number of agents;
2. the native vector env at B = 1, 16, 256, 1024 worlds of 4 drones (env-steps/s = B x steps/s),
   against mpe2's single env at N = 4 from table 1, in two states: fresh episodes (timed right
   after reset, drones near their bases) and steady state (after ``STEADY_STEPS`` steps of random
   actions, long enough for drones to reach the walls and stay in contact with them; no episode
   ends), and at B = 256 and 1024 with its worlds sharded over 1 and 2 worker processes;
3. VMAS ``navigation`` with 4 agents on CPU at the same B, with one and with two torch threads,
   and JaxMARL's MPE ``simple_spread`` (``MPE_simple_spread_v3``, 4 agents, 4 landmarks,
   continuous actions) on CPU at the same B: one ``jax.jit(jax.vmap(env.step))`` call steps the
   B envs (JaxMARL resets ended episodes inside its step, every 25 steps);
4. the pymunk-alone ceiling of one core for "one pymunk space per world": at B = 256 and 1024, the
   vector env's own B pymunk spaces, built by its reset (4 dynamic drone discs, a kinematic
   control body per drone dragging its disc through a pivot joint with the env's ``max_force``
   and ``max_bias``, the walls as static segments, the env's two collision handlers), stepped
   without the env in pure Python: each env step sets every control body's
   velocity from the same random actions as the vector env's, then steps each space ``substeps``
   times by ``dt / substeps`` (the defaults of ``WorldConfig``). It is timed fresh (from the start
   pads) and steady (after ``STEADY_STEPS`` steps), each called through ``Space.step`` and through
   Chipmunk's ``cpSpaceStep`` directly (the call the env makes, without ``Space.step``'s Python
   bookkeeping); the native vector env with one worker, fresh and steady, is given as a fraction
   of these worlds stepped per second;
5. the resident memory the vector env adds at B = 1024 (after its reset and 100 steps);
6. the neighbour search alone at growing N and constant density, to show it does not grow as N^2.

Method: every environment gets pre-sampled random actions (a pool of joint actions reused in turn),
so only the environments' own work is timed. Each configuration is warmed up, then given a fixed
number of steps chosen so that one timing takes about ``TARGET_S``. After the warm-ups every object is
frozen out of the garbage collector's reach (``gc.freeze``: otherwise a collection during one timing
walks the objects of all the configurations alive beside it), and each timing starts after
``PAUSE_S`` idle, so that the thread pools of the configuration before (XLA's, torch's) have stopped
spinning. Repeats are interleaved (repeat
k runs every configuration once) so that a drift in machine load hits all of them alike, and each
figure is the median over the repeats. An mset single env whose episode ends is reset inside the
timed loop; the vector env resets its worlds by itself; VMAS does not reset by itself and is left
running, as its step cost does not depend on it. JaxMARL's pool holds JAX arrays (the actions and
the B PRNG keys of each step); its step is compiled during setup, by one step, so compilation is in
neither the warm-up nor the timings, and each timed step waits for its results
(``jax.block_until_ready``) before the next is dispatched, so that JAX's asynchronous dispatch
cannot leave work running past the clock. It runs on XLA's CPU backend with its default threading.
The pymunk-alone worlds get their random actions as pre-computed Python tuples of velocities (the
env's action-to-velocity mapping, applied once to the pool), so no NumPy runs in their loop; they
never reset (the vector env's fresh worlds do when their episodes end). mpe2, VMAS and JaxMARL are
benchmark-only dependencies (``pip install mpe2``; ``pip install vmas`` needs torch;
``pip install jaxmarl "jax[cpu]"``); each is skipped when it does not import.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import math
import os
import platform
import resource
import statistics
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from importlib import metadata
from typing import Callable

import numpy as np

import mset_env
from mset_env.sim import spatial
from mset_env.sim.controller import velocity_commands


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats per configuration")
    parser.add_argument("--quick", action="store_true", help="1 repeat and short timings (smoke test)")
    parser.add_argument("--skip-mpe2", action="store_true", help="do not measure mpe2 simple_spread")
    parser.add_argument("--skip-vmas", action="store_true", help="do not measure VMAS navigation")
    parser.add_argument("--skip-jaxmarl", action="store_true", help="do not measure JaxMARL MPE simple_spread")
    return parser.parse_args()


SIZES = (1, 4, 16, 64, 256)  # drones in one single env (table 1)
BATCHES = (1, 16, 256, 1024)  # worlds in one vector env (table 2)
WORKER_BATCHES = (256, 1024)  # timed with 1 and 2 worker processes
CEILING_BATCHES = (256, 1024)  # worlds stepped by pymunk alone (the one-core ceiling)
JAXMARL_ENV = "MPE_simple_spread_v3"
STEADY_STEPS = 100  # 10 s of random actions: drones reach the walls (the issue measured 8 s)
VECTOR_DRONES = 4  # drones per world in the vector env, agents in VMAS navigation and JaxMARL simple_spread
POOL = 64  # pre-sampled joint actions, reused in turn
TARGET_S = 0.5  # duration of one timing
QUICK_TARGET_S = 0.1
PAUSE_S = 0.2  # idle before each timing: the thread pools of the one before (XLA's, torch's) stop spinning
MEMORY_BATCH = 1024
MEMORY_STEPS = 100
NEIGHBOUR_SIZES = (256, 1024, 4096, 16384)
NEIGHBOUR_RADIUS_M = 1.0
DENSE_MAX = 8192  # the dense distance matrix needs N^2 memory: not timed beyond this
SEED = 0

# A map that fits N drones: the lab testbed up to 16, then grids with more bases.
MAPS: dict[int, Callable[[], object]] = {
    16: lambda: "testbed",
    64: lambda: mset_env.grid(10, 10, "traffic", n_bases=16),
    256: lambda: mset_env.grid(16, 16, "traffic", n_bases=64),
}


def mission_for(n: int):
    return MAPS[min((k for k in MAPS if k >= n), default=max(MAPS))]()


# ---------------------------------------------------------------- environments under test
# Each setup returns ``run(steps)``, which steps its environment ``steps`` times.

def run_parallel(env, pool: list[dict], steps: int) -> None:
    for k in range(steps):
        env.step(pool[k % len(pool)])
        if not env.agents:
            env.reset()


def mset_parallel(n: int) -> Callable[[int], None]:
    env = mset_env.parallel_env(mission_for(n), n_drones=n, max_cycles=10**9)
    env.reset(seed=SEED)
    rng = np.random.default_rng(SEED)
    pool = [{a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.possible_agents} for _ in range(POOL)]
    return partial(run_parallel, env, pool)


def simple_spread_module():
    """mpe2's simple_spread module (mpe2 1.2 ships v4 only; older releases v3)."""
    importlib.import_module("mpe2")  # fails plainly when mpe2 is not installed
    for name in ("mpe2.simple_spread_v4", "mpe2.simple_spread_v3"):
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError:
            continue
    raise ImportError(f"mpe2 {version('mpe2')} has neither simple_spread_v4 nor simple_spread_v3")


def mpe2_parallel(n: int) -> Callable[[int], None]:
    env = simple_spread_module().parallel_env(N=n, max_cycles=10**9, continuous_actions=True)
    env.reset(seed=SEED)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(SEED + i)
    pool = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(POOL)]
    return partial(run_parallel, env, pool)


def run_batched(env, pool, steps: int) -> None:
    for k in range(steps):
        env.step(pool[k % len(pool)])


def vector_actions(b: int) -> np.ndarray:
    """(POOL, B, N, 2) float32 velocity actions in [-1, 1]."""
    rng = np.random.default_rng(SEED)
    return rng.uniform(-1, 1, (POOL, b, VECTOR_DRONES, 2)).astype(np.float32)


def mset_vector(b: int, pool: np.ndarray, workers: int = 1, steady: bool = False) -> Callable[[int], None]:
    """The vector env: fresh (its default episodes, timed from reset) or steady (no episode end,
    :data:`STEADY_STEPS` steps of random actions before any timing)."""
    kwargs = {"max_cycles": 10**9} if steady else {}
    venv = mset_env.vector_env("testbed", n_drones=VECTOR_DRONES, num_envs=b, num_workers=workers, **kwargs)
    venv.reset(seed=SEED)
    if steady:
        run_batched(venv, pool, STEADY_STEPS)
    return partial(run_batched, venv, pool)


def with_torch_threads(threads: int, run: Callable[[int], None], steps: int) -> None:
    import torch

    torch.set_num_threads(threads)
    run(steps)


def vmas_navigation(b: int, threads: int = 1) -> Callable[[int], None]:
    import torch
    import vmas

    env = vmas.make_env(scenario="navigation", num_envs=b, device="cpu", continuous_actions=True,
                        seed=SEED, n_agents=VECTOR_DRONES)
    env.reset()
    gen = torch.Generator().manual_seed(SEED)
    # One (B, 2) tensor per agent, in [-1, 1] (navigation's action range).
    pool = [[torch.rand(b, 2, generator=gen) * 2 - 1 for _ in range(VECTOR_DRONES)] for _ in range(POOL)]
    return partial(with_torch_threads, threads, partial(run_batched, env, pool))


def jaxmarl_module():
    """jaxmarl on JAX's CPU backend. Importing it prints which optional environments it found, and
    one of its modules (MABrax) resets ``sys.stdout`` and ``sys.stderr``: its prints are sent to
    the null device at the file-descriptor level and both streams are put back."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    streams = sys.stdout, sys.stderr
    streams[0].flush()
    saved_fd = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            try:
                return importlib.import_module("jaxmarl")
            finally:
                sys.stdout.flush()
                os.dup2(saved_fd, 1)
    finally:
        os.close(saved_fd)
        sys.stdout, sys.stderr = streams


def run_jax(step, block, carry: dict, pool: list, steps: int) -> None:
    state = carry["state"]
    for k in range(steps):
        keys, actions = pool[k % len(pool)]
        out = step(keys, state, actions)
        block(out)  # this step's results exist before the next is dispatched (and before the clock stops)
        state = out[1]
    carry["state"] = state


def jaxmarl_spread(b: int) -> Callable[[int], None]:
    """JaxMARL's MPE simple_spread, B envs of 4 agents and 4 landmarks (as mpe2's N = 4), stepped
    by one jitted, vmapped call; JaxMARL's step resets ended episodes itself."""
    import jax
    from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT

    env = jaxmarl_module().make(JAXMARL_ENV, num_agents=VECTOR_DRONES, num_landmarks=VECTOR_DRONES,
                                action_type=CONTINUOUS_ACT)
    reset_key, action_key, step_key = jax.random.split(jax.random.PRNGKey(SEED), 3)
    _, state = jax.jit(jax.vmap(env.reset))(jax.random.split(reset_key, b))
    step = jax.jit(jax.vmap(env.step))
    pool = []
    for k in range(POOL):  # (B PRNG keys, {agent: (B, 5) actions in [0, 1]}), its action space
        keys = jax.random.split(jax.random.fold_in(action_key, k), len(env.agents))
        actions = {a: jax.random.uniform(key, (b, env.action_space(a).shape[0])) for a, key in zip(env.agents, keys)}
        pool.append((jax.random.split(jax.random.fold_in(step_key, k), b), actions))
    pool = jax.block_until_ready(pool)
    run = partial(run_jax, step, jax.block_until_ready, {"state": state}, pool)
    run(1)  # compiles the step now: no compilation in the warm-up or the timings
    return run


def run_pymunk(worlds: list, pool: list, step, h: float, substeps: int, steps: int) -> None:
    for k in range(steps):
        for (handle, controls), velocities in zip(worlds, pool[k % len(pool)]):
            for ctrl, v in zip(controls, velocities):
                ctrl.velocity = v
            for _ in range(substeps):
                step(handle, h)


def pymunk_alone(b: int, pool: np.ndarray, direct: bool = False, steady: bool = False) -> Callable[[int], None]:
    """B worlds of :data:`VECTOR_DRONES` drones stepped by pymunk alone, through ``Space.step`` or
    (``direct``) Chipmunk's ``cpSpaceStep`` as the env calls it; the actions ``pool`` are the
    vector env's, made velocities by the env's own mapping, as Python tuples."""
    import pymunk

    # The vector env's own spaces (bodies, joints, walls, collision handlers), built by its reset,
    # then stepped without the env.
    venv = mset_env.vector_env("testbed", n_drones=VECTOR_DRONES, num_envs=b)
    venv.reset(seed=SEED)
    world = venv.core.world
    config = world.config
    velocities = velocity_commands(pool.astype(np.float64), world.preset.max_speed_mps)
    pool_v = [[[tuple(v) for v in drones] for drones in worlds] for worlds in velocities.tolist()]
    built = [(world.spaces[w], world._controls[w]) for w in range(b)]
    if direct:
        from pymunk._chipmunk_cffi import lib

        step, worlds = lib.cpSpaceStep, [(space._space, controls) for space, controls in built]
    else:
        step, worlds = pymunk.Space.step, built
    run = partial(run_pymunk, worlds, pool_v, step, config.dt_s / config.substeps, config.substeps)
    run.venv = venv  # keeps the spaces alive behind their cffi handles
    if steady:
        run(STEADY_STEPS)
    return run


# ---------------------------------------------------------------- timing and memory

@dataclass
class Case:
    """One configuration: ``rates`` holds its env-steps per second, one per repeat."""

    run: Callable[[int], None]
    env_steps: int  # env-steps per call of step: B for a batch, 1 for a single env
    steps: int = 0  # steps per timing, fixed after warm-up
    rates: list[float] = field(default_factory=list)

    def warm_up(self, target_s: float) -> None:
        """Step in doubling chunks for at least target_s / 2 (the first steps are slow: cold caches,
        first contacts), then fix the steps per timing from the last, warm chunk."""
        steps, spent = 1, 0.0
        while True:
            elapsed = self.time(steps)
            spent += elapsed
            if steps > 1 and spent >= target_s / 2:
                break
            steps *= 2
        self.steps = max(1, round(steps * target_s / elapsed))

    def time(self, steps: int) -> float:
        start = time.perf_counter()
        self.run(steps)
        return time.perf_counter() - start

    def measure(self) -> None:
        self.rates.append(self.steps * self.env_steps / self.time(self.steps))

    @property
    def median(self) -> float:
        return statistics.median(self.rates)


def rss_mb() -> float:
    """Resident memory of this process now (Linux), else its peak so far, in MB."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KB on Linux, bytes on macOS
        return peak / (1e6 if platform.system() == "Darwin" else 1e3)


def neighbour_table(repeats: int) -> list[tuple[int, float, float]]:
    """Median ms per call of pairs within 1 m at about four drones per square metre."""
    rows = []
    rng = np.random.default_rng(SEED)
    for n in NEIGHBOUR_SIZES:
        pos = rng.uniform(0, math.sqrt(n) * 0.5, (n, 2))
        ms = {}
        for name, fn in (("dense", spatial._dense), ("buckets", spatial._bucketed)):
            if name == "dense" and n > DENSE_MAX:
                ms[name] = math.nan
                continue
            reps = []
            for _ in range(repeats):
                start = time.perf_counter()
                fn(pos, NEIGHBOUR_RADIUS_M)
                reps.append(time.perf_counter() - start)
            ms[name] = statistics.median(reps) * 1e3
        rows.append((n, ms["dense"], ms["buckets"]))
    return rows


def rate(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def ratio(a: float, b: float) -> str:
    if math.isnan(a) or math.isnan(b):
        return "-"
    r = a / b
    return f"{r:,.0f}x" if r >= 100 else f"{r:.1f}x"


def fraction(a: float, b: float) -> str:
    return "-" if math.isnan(a) or math.isnan(b) else f"{a / b:.2f}"


def version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def unavailable(load: Callable[[], object]) -> str | None:
    """None when ``load()`` imports what it needs, else why not."""
    try:
        load()
    except Exception as exc:  # a broken install raises more than ImportError
        return f"{type(exc).__name__}: {exc}"
    return None


# ---------------------------------------------------------------- the run

def main() -> None:
    args = parse_args()
    repeats = 1 if args.quick else args.repeats
    target_s = QUICK_TARGET_S if args.quick else TARGET_S
    load_start = os.getloadavg()

    mpe2_why = "--skip-mpe2" if args.skip_mpe2 else unavailable(simple_spread_module)
    vmas_why = "--skip-vmas" if args.skip_vmas else unavailable(lambda: importlib.import_module("vmas"))
    jaxmarl_why = "--skip-jaxmarl" if args.skip_jaxmarl else unavailable(jaxmarl_module)
    if vmas_why is None:
        import torch

        torch.set_num_threads(1)

    print(f"python {platform.python_version()}, numpy {version('numpy')}, pymunk {version('pymunk')}, "
          f"mset-env {version('mset-env')}, mpe2 {version('mpe2')}, vmas {version('vmas')}, "
          f"torch {version('torch')}, jaxmarl {version('jaxmarl')}, jax {version('jax')}, jaxlib {version('jaxlib')}")
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"{platform.platform()}, {os.cpu_count()} CPUs ({affinity} usable), "
          f"load average at start {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}")
    print(f"{repeats} interleaved repeats, about {target_s:g} s per timing")
    if mpe2_why:
        print(f"mpe2 simple_spread skipped ({mpe2_why})")
    if vmas_why:
        print(f"VMAS navigation skipped ({vmas_why})")
    if jaxmarl_why:
        print(f"JaxMARL simple_spread skipped ({jaxmarl_why})")

    # Memory first, before the other environments fill a heap that the measured one could reuse;
    # a small vector env stepped beforehand keeps one-off costs (lazy imports, caches) out of it.
    small = min(BATCHES)
    vector_runs = {small: mset_vector(small, vector_actions(small))}
    vector_runs[small](MEMORY_STEPS)
    pool = vector_actions(MEMORY_BATCH)
    gc.collect()
    rss_before = rss_mb()
    vector_runs[MEMORY_BATCH] = mset_vector(MEMORY_BATCH, pool)
    vector_runs[MEMORY_BATCH](MEMORY_STEPS)
    memory_mb = rss_mb() - rss_before

    cases: dict[tuple[str, int], Case] = {}
    for n in SIZES:
        cases["mset", n] = Case(mset_parallel(n), 1)
        if not mpe2_why:
            cases["mpe2", n] = Case(mpe2_parallel(n), 1)
    for b in BATCHES:
        run = vector_runs[b] if b in vector_runs else mset_vector(b, vector_actions(b))
        cases["vector", b] = Case(run, b)
        cases["vector steady", b] = Case(mset_vector(b, vector_actions(b), steady=True), b)
        if b in WORKER_BATCHES:
            cases["vector 2 workers", b] = Case(mset_vector(b, vector_actions(b), workers=2), b)
            cases["vector steady 2 workers", b] = Case(mset_vector(b, vector_actions(b), workers=2, steady=True), b)
        if not vmas_why:
            cases["vmas", b] = Case(vmas_navigation(b), b)
            cases["vmas 2 threads", b] = Case(vmas_navigation(b, threads=2), b)
        if not jaxmarl_why:
            cases["jaxmarl", b] = Case(jaxmarl_spread(b), b)
    for b in CEILING_BATCHES:
        for direct, call in ((False, "Space.step"), (True, "cpSpaceStep")):
            for steady, state in ((False, "fresh"), (True, "steady")):
                cases[f"pymunk {call} {state}", b] = Case(pymunk_alone(b, vector_actions(b), direct, steady), b)

    for case in cases.values():
        case.warm_up(target_s)
    # Every configuration's objects live side by side (thousands of pymunk spaces): frozen, the
    # garbage collector does not walk them all again in the timings of the others.
    gc.collect()
    gc.freeze()
    for _ in range(repeats):
        for case in cases.values():
            time.sleep(PAUSE_S)
            case.measure()

    def median(kind: str, size: int) -> float:
        return cases[kind, size].median if (kind, size) in cases else math.nan

    print("\nSingle PettingZoo env, env-steps/s (median):\n")
    print("| N | mset-env | mpe2 simple_spread | ratio |")
    print("|---|---|---|---|")
    for n in SIZES:
        ours, theirs = median("mset", n), median("mpe2", n)
        print(f"| {n} | {rate(ours)} | {rate(theirs)} | {ratio(ours, theirs)} |")

    mpe2_4 = median("mpe2", VECTOR_DRONES)
    print(f"\nVector env, {VECTOR_DRONES} drones per world, env-steps/s = B x steps/s (median):\n")
    print(f"| B | mset-env vector, fresh | steady | VMAS navigation (CPU, 1 thread) | VMAS, 2 threads "
          f"| JaxMARL simple_spread (CPU, jit + vmap) | fresh vs VMAS 1 thread | fresh vs JaxMARL "
          f"| fresh vs mpe2 single (N = {VECTOR_DRONES}) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b in BATCHES:
        ours, theirs, jax_rate = median("vector", b), median("vmas", b), median("jaxmarl", b)
        print(f"| {b} | {rate(ours)} | {rate(median('vector steady', b))} | {rate(theirs)} "
              f"| {rate(median('vmas 2 threads', b))} | {rate(jax_rate)} | {ratio(ours, theirs)} "
              f"| {ratio(ours, jax_rate)} | {ratio(ours, mpe2_4)} |")

    print("\nVector env sharded over worker processes (num_workers), env-steps/s (median):\n")
    print("| B | fresh, 1 worker | fresh, 2 workers | speed-up | steady, 1 worker | steady, 2 workers | speed-up |")
    print("|---|---|---|---|---|---|---|")
    for b in WORKER_BATCHES:
        f1, f2 = median("vector", b), median("vector 2 workers", b)
        s1, s2 = median("vector steady", b), median("vector steady 2 workers", b)
        print(f"| {b} | {rate(f1)} | {rate(f2)} | {ratio(f2, f1)} | {rate(s1)} | {rate(s2)} | {ratio(s2, s1)} |")

    print(f"\npymunk alone (one core) vs the vector env, {VECTOR_DRONES} drones per world, worlds stepped per "
          f"second (median); the vector env with 1 worker as a fraction of each ceiling:\n")
    print("| B | state | pymunk alone, Space.step | pymunk alone, cpSpaceStep | vector env, 1 worker "
          "| of the Space.step ceiling | of the cpSpaceStep ceiling |")
    print("|---|---|---|---|---|---|---|")
    for b in CEILING_BATCHES:
        for state, kind in (("fresh", "vector"), ("steady", "vector steady")):
            ours = median(kind, b)
            wrapped, direct = median(f"pymunk Space.step {state}", b), median(f"pymunk cpSpaceStep {state}", b)
            print(f"| {b} | {state} | {rate(wrapped)} | {rate(direct)} | {rate(ours)} "
                  f"| {fraction(ours, wrapped)} | {fraction(ours, direct)} |")

    print(f"\nMemory: the vector env at B = {MEMORY_BATCH}, N = {VECTOR_DRONES} adds {memory_mb:.1f} MB "
          f"resident (after reset and {MEMORY_STEPS} steps).")

    print("\nNeighbour search alone (pairs within 1 m, constant density), median ms per call:\n")
    print("| N | dense matrix | buckets |")
    print("|---|---|---|")
    for n, dense, buckets in neighbour_table(repeats):
        dense_txt = "-" if math.isnan(dense) else f"{dense:.2f}"
        print(f"| {n:,} | {dense_txt} | {buckets:.2f} |")

    print("\nTimings (steps per timing; env-steps/s min to max over the repeats):")
    for (kind, size), case in cases.items():
        letter = "B" if kind.startswith(("vector", "vmas", "jaxmarl", "pymunk")) else "N"
        print(f"  {kind} {letter}={size}: {case.steps} steps; {rate(min(case.rates))} to {rate(max(case.rates))}")
    load_end = os.getloadavg()
    print(f"load average at end {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}")


if __name__ == "__main__":
    main()
