"""The ``mset`` command line."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

from .files import parse_json, shown
from .sim.checks import did_you_mean


def _version() -> str:
    from mset_env import __version__

    return __version__


__all__ = ["main"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _positive_real(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number > 0")
    return value


def _worlds(text: str) -> int | tuple[int, int]:
    """``W`` (worlds of every drone count) or ``N:W`` (worlds of N drones)."""
    n, sep, w = text.rpartition(":")
    if not sep:
        return _positive_int(text)
    try:
        return _positive_int(n), _positive_int(w)
    except argparse.ArgumentTypeError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not W or N:W ({err})") from None


def _worlds_per_size(values: list) -> int | dict[int, int]:
    pairs = [v for v in values if isinstance(v, tuple)]
    if not pairs and len(values) == 1:
        return values[0]
    if len(pairs) != len(values):
        raise SystemExit("mset train: error: --worlds-per-size takes one number W or pairs N:W "
                         f"(e.g. 1:48 2:16), not both: {' '.join(map(str, values))}")
    return dict(pairs)


def _mission_counts(text: str) -> tuple[str, tuple[int, ...]]:
    """``MISSION:COUNTS``, the counts a range ``1-4`` or a list ``2,4,8``."""
    mission, sep, counts = text.rpartition(":")
    if not sep or not mission:
        raise argparse.ArgumentTypeError(f"{text!r} is not MISSION:COUNTS (e.g. testbed:1-4, mset-random3x3:4,8,16)")
    try:
        if "-" in counts:
            lo, hi = (int(x) for x in counts.split("-", 1))
            values = tuple(range(lo, hi + 1))
        else:
            values = tuple(int(x) for x in counts.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: the drone counts {counts!r} are not a range (1-4) or a list "
                                         f"(2,4,8)") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: drone counts must be >= 1")
    return mission, values


def _env_options(args) -> dict:
    """The ``--env`` settings as a dict; a key that names no env setting is a ``ValueError`` (with
    a suggestion when it is close to one)."""
    from mset_env.sim.settings import SETTINGS

    env = dict(args.env or ())
    for key in env:
        if key not in SETTINGS.names():
            raise ValueError(f"--env {key}=...: {key!r} is no env setting{did_you_mean(key, SETTINGS.names())} "
                             f"(docs/environment.md, 'Settings and their bounds')")
    return env


def _key_value(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    if len(value) > 10_000:
        raise argparse.ArgumentTypeError(f"the value of {key} is {len(value)} characters long (at most 10000)")
    try:
        return key, parse_json(value)
    except json.JSONDecodeError:
        return key, value  # a plain string
    except ValueError:  # a key named twice in an object: which one was meant?
        raise argparse.ArgumentTypeError(f"the value of {key} names a key twice: {shown(value)}") from None
    except RecursionError:
        raise argparse.ArgumentTypeError(f"the value of {key} is nested too deeply") from None


def _out_folder(text: str) -> Path:
    if not text.strip():
        raise argparse.ArgumentTypeError("the output folder must not be empty")
    return Path(text)


def _training_env_args(parser: argparse.ArgumentParser) -> None:
    """The environment a training run uses (shared by every framework)."""
    parser.add_argument("--mission", default="testbed", help="the mission to train on (default testbed)")
    parser.add_argument("--drones", type=_positive_int, nargs="+", default=None,
                        help="drones per env; sb3 takes several counts to train one policy on all of them")
    parser.add_argument("--action-mode", choices=["waypoint", "velocity"], default="waypoint",
                        help="the env's action mode (default waypoint)")
    parser.add_argument("--max-cycles", type=_positive_int, default=None,
                        help="decisions per episode (default: the task's own; the recipe's whole mission "
                             "ends when the battery's hover time has passed: 420 decisions)")
    parser.add_argument("--action-repeat", type=_positive_int, default=None,
                        help="world steps each decision is held for (the recipe: 10, one decision per second)")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mset", description="M-SET drone-swarm sensing environments")
    parser.add_argument("--version", action="version", version=f"mset-env {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="quick benchmark on the embedded testbed: table, figure, animation")
    demo.add_argument("--out", type=_out_folder, default=Path("mset-demo"),
                      help="folder for results, figure and animation (default ./mset-demo)")
    demo.add_argument("--workers", type=_positive_int, default=None, help="processes (default: all cores)")
    demo.add_argument("--no-animation", action="store_true", help="skip the GIF")
    bench = sub.add_parser("bench", help="the paper's evaluation: methods x drones x maps x seeds")
    bench.add_argument("--preset", choices=sorted([*_presets(), "mset-results"]), default="paper",
                       help="paper (testbed, N 1-4, 40 maps, the four methods), quick, large, scale, or "
                            "mset-results (M-SET's committed tables rebuilt at plan level: 2x3 and 3x3 maps, "
                            "N 1-16, none / CA / PF, no physics flown)")
    bench.add_argument("--config", type=Path, default=None, help="a JSON file of sweep settings")
    bench.add_argument("--methods", nargs="+", default=None,
                       help="methods (epos epos-ca epos-pf greedy-pf random, a model path, a folder of "
                            "training seeds <folder>/seed-<s>/model.npz, module:factory)")
    bench.add_argument("--trust-model", action="store_true",
                       help="allow methods whose loading can run code (SB3 zip, RLlib checkpoint, module:factory)")
    bench.add_argument("--insist", action="store_true",
                       help="let trained models fly drone counts or missions outside their training range (warned)")
    bench.add_argument("--drones", type=int, nargs="+", default=None, help="drone counts (1..256)")
    bench.add_argument("--maps", default=None,
                       help="seeded maps: a range (1000-1039) or a list (3,7,9); a bare count (40: maps 0-39) is "
                            "deprecated (default: the preset's, paper: 0-39)")
    bench.add_argument("--seeds", type=int, nargs="+", default=None, help="episode seeds (>= 0)")
    bench.add_argument("--missions", nargs="+", default=None,
                       help="built-in missions or M-SET mission CSVs (default: the preset's; paper: testbed)")
    bench.add_argument("--action-mode", choices=["velocity", "waypoint"], default=None,
                       help="one action mode for every method (default: each method's own: velocity for the "
                            "paper's methods, a trained model's own mode, decision period and task)")
    bench.add_argument("--max-cycles", type=int, default=None,
                       help="episode length in steps (default: the mission's time limit)")
    bench.add_argument("--env", type=_key_value, nargs="+", default=None, metavar="KEY=VALUE",
                       help="more env arguments, e.g. action_repeat=10 reward_mode=individual")
    bench.add_argument("--out", default=None,
                       help="the sweep's folder (one sweep at a time; a rerun resumes; default ./mset-bench, "
                            "./mset-results for --preset mset-results)")
    bench.add_argument("--workers", type=_positive_int, default=None, help="local processes (default: all cores)")
    bench.add_argument("--ray", action="store_true", help="run the sweep as Ray tasks")
    bench.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    run = sub.add_parser("run", help="fly one mission with a policy and print its report")
    run.add_argument("--mission", default="testbed",
                     help="built-in name (testbed, grid5x5, grid5x5-gaussian, ...) or an M-SET mission CSV")
    run.add_argument("--mission-seed", type=int, default=None, help="seed of generated requirements")
    run.add_argument("--drones", type=_positive_int, default=4, help="drones of the swarm (default 4)")
    run.add_argument("--action-mode", choices=["velocity", "waypoint"], default=None,
                     help="the env's action mode (default: the policy's own; the paper's methods fly in velocity "
                          "mode, a trained model in the mode it was trained in)")
    run.add_argument("--policy", default="epos-pf",
                     help="epos, epos-ca, epos-pf, greedy-pf, random, module:factory or a model path")
    run.add_argument("--trust-model", action="store_true",
                     help="allow a policy whose loading can run code (SB3 zip, RLlib checkpoint, module:factory)")
    run.add_argument("--insist", action="store_true",
                     help="let a trained model fly a drone count or mission outside its training range (warned)")
    run.add_argument("--seed", type=int, default=0, help="episode and planning seed")
    run.add_argument("--max-cycles", type=_positive_int, default=None,
                     help="episode length in steps (default: the mission's time limit)")
    run.add_argument("--env", type=_key_value, nargs="+", default=None, metavar="KEY=VALUE",
                     help="more env arguments, e.g. action_repeat=10 (trained models need their training env)")
    run.add_argument("--plans", type=Path, default=None, help="fly an M-SET waypoint plan file instead of planning")
    run.add_argument("--render", type=Path, default=None,
                     help="write an animation (.gif, or .mp4 with imageio-ffmpeg), with a heads-up display")
    run.add_argument("--render-speed", type=_positive_real, default=None, metavar="X",
                     help="simulated seconds per second of playback (default 2: a frame at most every 0.1 s of "
                          "the mission, whatever the decision period)")
    run.add_argument("--record", type=Path, default=None, help="write the episode trace as JSON")
    run.add_argument("--json", action="store_true", help="print the report as JSON")
    train = sub.add_parser("train", help="train RL agents on the environment")
    tsub = train.add_subparsers(dest="framework", required=True)
    sb3 = tsub.add_parser("sb3", help="PPO with parameter sharing (stable-baselines3 on the native vector env)")
    _training_env_args(sb3)
    sb3.add_argument("--timesteps", type=_positive_int, default=None, help="default: the recipe's")
    sb3.add_argument("--worlds-per-size", type=_worlds, nargs="+", default=None, metavar="W|N:W",
                     help="worlds per swarm size in the training vector env: W of every drone count, or "
                          "N:W for each drone count N (default: the recipe's)")
    sb3.add_argument("--workers", type=_positive_int, default=1,
                     help="worker processes stepping each swarm size's worlds (the same model for every count)")
    sb3.add_argument("--train-on", type=_mission_counts, nargs="+", default=None, metavar="MISSION:COUNTS",
                     help="several missions, each with its drone counts, for one policy (e.g. testbed:1-4 "
                          "mset-random3x3:4,8,16; needs --env observation=local when their cells differ)")
    sb3.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    sb3.add_argument("--seeds", type=int, nargs="+", default=None,
                     help="train one model per seed, each in <out>/seed-<s> (instead of --seed)")
    sb3.add_argument("--cost-budget", type=_positive_real, default=None,
                     help="PPO-Lagrangian: keep the mean episode cost per drone (infos['cost']) at most this "
                          "(default: no constraint)")
    sb3.add_argument("--lagrangian-lr", type=_positive_real, default=None,
                     help="the Lagrange multiplier's dual-ascent step, relative to the budget (default 1.0)")
    sb3.add_argument("--reward-weight", type=_key_value, nargs="+", default=None, metavar="NAME=VALUE",
                     help="reward weights over the defaults, e.g. risk=5 (names: mismatch, energy, risk, contact, "
                          "land, stranded, unmet)")
    sb3.add_argument("--env", type=_key_value, nargs="+", default=None, metavar="KEY=VALUE",
                     help="more env arguments over the recipe's (task, waypoint_control, reward_mode, ...)")
    sb3.add_argument("--checkpoint-every", type=int, default=0,
                     help="timesteps between checkpoints (0: none); each flies like a final model")
    sb3.add_argument("--resume", action="store_true",
                     help="continue from the latest checkpoint in --out (needs --checkpoint-every)")
    sb3.add_argument("--eval-every", type=int, default=0,
                     help="timesteps between held-out evaluations (maps outside the training pool; 0: none)")
    sb3.add_argument("--log", choices=["csv", "tensorboard"], default="csv",
                     help="csv (logs/progress.csv), or tensorboard besides it")
    sb3.add_argument("--no-progress", action="store_true", help="no progress bar")
    sb3.add_argument("--out", type=Path, default=Path("mset-train"), help="output folder (default ./mset-train)")
    rl = tsub.add_parser("rllib", help="RLlib multi-agent PPO with a shared policy (local or a Ray cluster)")
    _training_env_args(rl)
    rl.add_argument("--iterations", type=_positive_int, default=50, help="PPO iterations (default 50)")
    rl.add_argument("--train-batch-size", type=_positive_int, default=2000,
                    help="agent steps per PPO iteration (default 2000)")
    rl.add_argument("--num-env-runners", type=int, default=0,
                    help="RLlib env-runner processes (default 0: sample in the learner's process)")
    rl.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    rl.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    rl.add_argument("--out", type=Path, default=Path("mset-train-rllib"),
                    help="output folder (default ./mset-train-rllib)")
    bm = tsub.add_parser("benchmarl", help="BenchMARL's MAPPO, IPPO, QMIX, MASAC, ... on an mset task "
                                           "(the benchmarl extra, in its own environment)",
                         description="The arguments are BenchMARL's Hydra overrides, e.g. algorithm=mappo "
                                     "task=mset/testbed experiment.max_n_frames=1000000 seed=1. Tasks: "
                                     "mset/testbed, mset/swarm. Defaults over BenchMARL's: task=mset/testbed, "
                                     "experiment.loggers=[csv], experiment.prefer_continuous_actions=false "
                                     "(waypoint actions).")
    bm.add_argument("overrides", nargs=argparse.REMAINDER, metavar="KEY=VALUE")
    epos = sub.add_parser("epos", help="run I-EPOS on a Java EPOS configuration (drop-in replacement)")
    epos.add_argument("conf", type=Path, nargs="?", default=Path("conf") / "epos.properties",
                      help="an epos.properties file (default: conf/epos.properties); datasets/<dataset>/ "
                           "is looked up in the working directory, as the Java tool does, then beside it")
    epos.add_argument("--out", type=Path, default=None,
                      help="output folder (default: output/<dataset>_<unix-seconds>/ in the working directory)")
    epos.add_argument("--numpy-rng", action="store_true",
                      help="use the default mode (NumPy RNG, documented goal scaling) instead of "
                           "reproducing the Java program exactly")
    epos.add_argument("--seed", type=int, default=None,
                      help="seed of the --numpy-rng mode's shuffles and tie-breaks (default 0)")
    fly = sub.add_parser("fly", help="replay a recorded trace on Crazyflies (a dry run unless --live)")
    fly.add_argument("trace", type=Path, help="a trace written by `mset run --record`")
    fly.add_argument("--uris", nargs="+", default=None,
                     help="one Crazyflie link URI per drone, in the trace's drone order (needed with --live)")
    fly.add_argument("--live", action="store_true", help="fly the real drones (default: a dry run)")
    fly.add_argument("--mode", choices=["waypoints", "setpoints"], default="waypoints",
                     help="compressed go_to legs, or the recorded velocity commands as setpoints")
    fly.add_argument("--tolerance", type=float, default=0.02, help="waypoint compression tolerance (m)")
    fly.add_argument("--smooth", action="store_true", help="smooth (non-linear) go_to legs")
    fly.add_argument("--takeoff-s", type=float, default=2.0, help="seconds of the take-off to the flight height (default 2)")
    fly.add_argument("--land-s", type=float, default=2.0, help="seconds of the landing (default 2)")
    fly.add_argument("--lab", type=Path, default=None,
                     help="the lab configuration, a JSON object of settings (default: the M-SET testbed)")
    fly.add_argument("--margin", type=float, default=None, help="geofence margin around the lab's arena (m)")
    fly.add_argument("--min-separation", type=float, default=None, help="minimum separation (m)")
    fly.add_argument("--allow-separation-below-floor", action="store_true",
                     help="accept a minimum separation below the 0.15 m floor (never 0 or less)")
    fly.add_argument("--max-speed", type=float, default=None, help="speed limit (m/s)")
    fly.add_argument("--max-accel", type=float, default=None, help="acceleration limit (m/s^2)")
    fly.add_argument("--start-charge", type=float, default=None,
                     help="battery charge assumed at take-off, a fraction of full (default 1)")
    fly.add_argument("--battery-reserve", type=float, default=None, help="battery fraction never planned")
    fly.add_argument("--max-deviation", type=float, default=None,
                     help="how far the flight may stray from the recorded positions (m)")
    fly.add_argument("--low-battery-v", type=float, default=3.0, help="land a drone below this vbat (V, 2.8 to 4.2)")
    fly.add_argument("--on-link-lost", choices=["land", "continue"], default="land",
                     help="what a drone does when its radio link is lost (default land)")
    fly.add_argument("--log", type=Path, default=Path("mset-flight"),
                     help="folder for the flight logs (refused if it holds files, unless --overwrite-log)")
    fly.add_argument("--overwrite-log", action="store_true", help="overwrite the logs of an earlier flight")
    energy = sub.add_parser("energy", help="energy per drone from a pm.vbat log, against the power model")
    energy.add_argument("log", type=Path, help="M-SET's executor log or a telemetry.csv of `mset fly`")
    energy.add_argument("--json", action="store_true", help="print the energies as JSON")
    export = sub.add_parser("export-model", help="write a trusted SB3 zip, RLlib checkpoint or BenchMARL "
                                                 "checkpoint as a weights-only model")
    export.add_argument("source", type=Path, help="an SB3 model .zip, an RLlib checkpoint folder, or a BenchMARL "
                                                  "checkpoint_*.pt (an mset task, waypoint actions)")
    export.add_argument("out", type=Path, help="the new model's stem: OUT.npz and OUT.json (or a folder)")
    export.add_argument("--trust-model", action="store_true", required=True,
                        help="required: reading the source unpickles it, which can run code")
    ids = sub.add_parser("ids", help="list the registered environment ids")
    ids.add_argument("--gymnasium", action="store_true", help="list the centralised Gymnasium ids")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    commands = {"demo": _demo, "bench": _bench, "epos": _epos, "run": _run, "train": _train, "fly": _fly,
                "energy": _energy, "ids": _ids, "export-model": _export_model}
    with _sigterm_as_interrupt():
        try:
            return commands[args.command](args)
        except BrokenPipeError:  # the reader went away (`mset ids | head`): stop quietly, as Unix tools do
            with contextlib.suppress(OSError, ValueError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            return 1


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM ends a command as Ctrl-C does (a ``KeyboardInterrupt``): sweeps keep their finished
    runs and shut their worker pools down, so nothing is left behind (processes, semaphores).
    Only in the main thread; the previous handler is restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _ids(args) -> int:
    import mset_env

    for name in (mset_env.gymnasium_ids() if args.gymnasium else mset_env.pettingzoo_ids()):
        print(name)
    return 0


def _train_benchmarl(overrides: list[str]) -> int:
    bad = [o for o in overrides if "=" not in o]
    if bad:
        print(f"mset train benchmarl: {' '.join(bad)}: arguments are Hydra overrides KEY=VALUE "
              f"(e.g. algorithm=mappo task=mset/testbed)", file=sys.stderr)
        return 2
    try:
        from mset_env.train.benchmarl_task import main as benchmarl_main
    except ImportError as exc:
        print(f"mset train benchmarl: {exc}; install the benchmarl extra in its own environment "
              f"(docs/training.md, \"Training with BenchMARL\")", file=sys.stderr)
        return 2
    try:
        benchmarl_main(overrides)
    except SystemExit as exc:  # Hydra reports a bad override and exits
        return exc.code if isinstance(exc.code, int) else 2
    return 0


def _train(args) -> int:
    if args.framework == "benchmarl":
        return _train_benchmarl(args.overrides)
    if args.framework == "rllib" and args.drones and len(args.drones) > 1:
        print("mset train rllib: --drones takes one count", file=sys.stderr)
        return 2
    # Settings left out on the command line keep the training config's defaults (the recipe).
    common = dict(mission=args.mission, action_mode=args.action_mode, seed=args.seed)
    common.update({k: v for k, v in (("max_cycles", args.max_cycles), ("action_repeat", args.action_repeat))
                   if v is not None})
    if args.drones:
        common["n_drones"] = args.drones[0] if len(args.drones) == 1 else tuple(args.drones)
    try:
        if args.framework == "rllib":
            from mset_env.train.rllib import RLlibConfig, train

            config = RLlibConfig(**common, iterations=args.iterations, train_batch_size=args.train_batch_size,
                                 minibatch_size=max(1, min(250, args.train_batch_size // 4)),
                                 num_env_runners=args.num_env_runners, address=args.address)
            amount = f"{config.iterations} iterations"
        else:
            from mset_env.train.sb3 import RECIPE, SB3Config, train, train_seeds

            worlds = args.worlds_per_size and _worlds_per_size(args.worlds_per_size)
            given = {k: v for k, v in (("timesteps", args.timesteps), ("worlds_per_size", worlds),
                                       ("cost_budget", args.cost_budget), ("lagrangian_lr", args.lagrangian_lr))
                     if v is not None}
            env_kwargs = {**RECIPE.env_kwargs, **_env_options(args)}
            if args.reward_weight:
                env_kwargs["reward_weights"] = {**env_kwargs.get("reward_weights", {}), **dict(args.reward_weight)}
            if args.train_on:
                given["missions"] = tuple(args.train_on)
            config = SB3Config(**common, **given, env_kwargs=env_kwargs, checkpoint_every=args.checkpoint_every,
                               eval_every=args.eval_every, log=args.log)
            amount = f"{config.timesteps} timesteps"
        start = time.perf_counter()
        if args.framework == "rllib":
            path = train(config, args.out)
        elif args.seeds:
            paths = train_seeds(config, args.seeds, args.out, progress=not args.no_progress, num_workers=args.workers,
                                resume=args.resume)
            amount = f"{len(paths)} seeds x {config.timesteps} timesteps"
            path = ", ".join(str(p) for p in paths)
        else:
            path = train(config, args.out, progress=not args.no_progress, num_workers=args.workers, resume=args.resume)
    except (ImportError, ValueError) as exc:
        print(f"mset train: {exc}", file=sys.stderr)
        return 2
    except TypeError as exc:  # an --env keyword the env does not take
        print(f"mset train: --env: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output that cannot be written, or a link planted at its name
        print(f"mset train: cannot write {exc.filename or args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"trained {amount} in {time.perf_counter() - start:.1f} s; saved to {path}")
    return 0


def _export_model(args) -> int:
    from mset_env.policies.policy import make_policy
    from mset_env.policies.models import model_paths

    out = args.out / "model" if args.out.is_dir() else args.out
    if args.source.suffix == ".pt" and args.source.is_file():  # a BenchMARL checkpoint
        try:
            from mset_env.train.benchmarl_task import export_checkpoint

            path = export_checkpoint(args.source, out)
        except (ImportError, ValueError) as exc:
            print(f"mset export-model: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"mset export-model: {exc.filename or args.source}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - unpickling a damaged checkpoint can raise anything
            print(f"mset export-model: {args.source}: cannot load the BenchMARL checkpoint "
                  f"({type(exc).__name__}: {exc})", file=sys.stderr)
            return 2
        print(f"weights-only model in {path} and {model_paths(path)[1]}")
        return 0
    try:
        if not args.source.exists():
            raise ValueError(f"{args.source}: no such file or folder")
        policy = make_policy(str(args.source), trust=args.trust_model)
    except (ImportError, ValueError, OSError) as exc:
        print(f"mset export-model: {exc}", file=sys.stderr)
        return 2
    try:
        if hasattr(policy, "model"):  # SB3
            from mset_env.train.sb3 import export_sb3

            path = export_sb3(policy.model, out, policy.trained_with, {"source": str(args.source)})
        elif hasattr(policy, "module"):  # RLlib
            from mset_env.train.rllib import export_rllib

            path = export_rllib(policy.module, out, policy.trained_with, {"source": str(args.source)})
        else:
            raise ValueError(f"{args.source}: already a weights-only model")
    except (ImportError, ValueError) as exc:
        print(f"mset export-model: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the source was read: writing the model failed
        target = model_paths(out)[0]
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(target) else ""
        print(f"mset export-model: cannot write the model {target}: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    print(f"weights-only model in {path} and {model_paths(path)[1]}")
    return 0


# The env arguments `mset run` sets from its own options.
_RUN_OPTIONS = {"mission": "--mission", "n_drones": "--drones", "mission_seed": "--mission-seed",
                "action_mode": "--action-mode", "max_cycles": "--max-cycles", "render_mode": "--render"}


def _run(args) -> int:
    import mset_env
    from mset_env.policies.policy import flight_env, make_policy
    from mset_env.envs.render import PLAYBACK_SPEED, Recording
    from mset_env.policies.rollout import run_episode
    from mset_env.policies.trace import TraceRecorder

    try:
        for key in _env_options(args):
            if key in _RUN_OPTIONS:
                raise ValueError(f"--env {key}=... is set by {_RUN_OPTIONS[key]}; use that option")
        kwargs = {"plans": str(args.plans)} if args.plans else {}
        policy = make_policy(args.policy, trust=args.trust_model, **kwargs)
        policy.insist = args.insist
        # A trained model flies in its own mode, decision period and task unless told otherwise.
        max_cycles, action_mode, env_kwargs = flight_env(policy, args.action_mode, args.max_cycles,
                                                         _env_options(args))
        env = mset_env.parallel_env(args.mission, n_drones=args.drones, mission_seed=args.mission_seed,
                                    action_mode=action_mode, max_cycles=max_cycles,
                                    render_mode="rgb_array" if args.render else None, **env_kwargs)
        recorder = TraceRecorder(env) if args.record else None
        env.unwrapped.render_label = str(args.policy)
        recording = Recording(args.render_speed or PLAYBACK_SPEED) if args.render else None
    except (ValueError, TypeError) as exc:
        print(f"mset run: {exc}", file=sys.stderr)
        return 2

    def on_step(env, actions) -> None:
        if recorder is not None:
            recorder.on_step(env, actions)
        if recording is not None:
            recording.add(env.render(), env.unwrapped.world.time_s)

    try:
        report = run_episode(env, policy, seed=args.seed, on_step=on_step)
    except ValueError as exc:  # the policy cannot fly this env (action mode, plan file, a model's spaces)
        print(f"mset run: {exc}", file=sys.stderr)
        return 2
    trace = recorder.finish(policy=str(args.policy), seed=args.seed,
                            mission_seed=args.mission_seed) if recorder is not None else None
    env.close()
    print(report.to_json(indent=2) if args.json else report.as_table())
    schedule = getattr(policy, "schedule", None)
    if schedule is not None and not args.json:
        print(f"schedule: {schedule.summary()}")
    try:  # each written beside its name and renamed over it: a link planted there is replaced
        if trace is not None:
            trace.save(args.record)
        if recording is not None:
            recording.save(args.render)
    except OSError as exc:
        print(f"mset run: cannot write {exc.filename or 'the output'}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except (ValueError, ImportError) as exc:  # an animation format that cannot be written
        print(f"mset run: {exc}", file=sys.stderr)
        return 2
    if recording is not None:
        print(f"animation in {args.render} ({len(recording.frames)} frames, {recording.playback_s:.1f} s of playback "
              f"at {recording.speed:g}x)")
    if args.record:
        print(f"trace in {args.record}")
    return 0


def _fly(args) -> int:
    from dataclasses import replace

    from mset_env import hardware as hw

    given = {"margin_m": args.margin, "min_separation_m": args.min_separation, "max_speed_mps": args.max_speed,
             "max_accel_mps2": args.max_accel, "start_charge": args.start_charge,
             "battery_reserve": args.battery_reserve, "max_deviation_m": args.max_deviation}
    try:
        safety = hw.Safety(low_battery_v=args.low_battery_v, on_link_lost=args.on_link_lost)
        lab = replace(hw.load_lab(args.lab) if args.lab else hw.TESTBED_LAB,
                      **{k: v for k, v in given.items() if v is not None})
        trace = hw.load_trace(args.trace)
        if args.mode == "waypoints":
            plan = hw.plan_waypoints(trace, tolerance_m=args.tolerance, takeoff_s=args.takeoff_s,
                                     land_s=args.land_s, linear=not args.smooth)
        else:
            plan = hw.plan_setpoints(trace, takeoff_s=args.takeoff_s, land_s=args.land_s)
        if args.uris is None:
            if args.live:
                raise ValueError("--live needs --uris: one Crazyflie link URI per drone")
            uris = [f"radio://0/80/2M/E7E7E7E7{i:02X}" for i in range(plan.n_drones)]  # placeholders
        else:
            uris = list(args.uris)
        hw.check_plan(plan, uris, lab, allow_separation_below_floor=args.allow_separation_below_floor)
        backend = (hw.CflibBackend(uris) if args.live
                   else hw.DryRunBackend(uris, [d.start for d in plan.drones],
                                         battery_fraction=[lab.start_charge] * plan.n_drones))
    except (ValueError, ImportError) as exc:
        print(f"mset fly: {exc}", file=sys.stderr)
        return 2
    legs = sum(len(d.legs) for d in plan.drones) if plan.mode == "waypoints" else None
    print(f"{'LIVE flight' if args.live else 'dry run'}: {plan.n_drones} drones, {plan.duration_s:.1f} s, "
          + (f"{legs} go_to legs" if legs is not None else f"setpoints every {plan.dt_s:g} s") + f"; logs in {args.log}")
    try:
        result = hw.fly(plan, backend, args.log, safety, lab=lab,
                        allow_separation_below_floor=args.allow_separation_below_floor,
                        overwrite_log=args.overwrite_log)
    except hw.FlightRefused as exc:  # before anything moved
        print(f"mset fly: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mset fly: interrupted; every drone was told to land (see events.csv)", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the drones have been landed; report and exit
        print(f"mset fly: {type(exc).__name__}: {exc}; every drone was told to land (see {args.log}/events.csv)",
              file=sys.stderr)
        return 1
    print(f"{'completed' if result.completed else 'ended early'} in {result.duration_s:.1f} s"
          + (f"; landed early: {result.landed_early}" if result.landed_early else "")
          + (f"; links lost: {result.lost}" if result.lost else ""))
    for failure in result.failures:
        print(f"mset fly: failed: {failure}; every drone was told to land", file=sys.stderr)
    if not args.live:
        from mset_env.hardware.flight import TelemetryError, load_telemetry, tracking_error

        try:
            telemetry = load_telemetry(args.log / "telemetry.csv")
        except TelemetryError as exc:
            print(f"mset fly: {exc}", file=sys.stderr)
            return 2
        for agent, e in tracking_error(trace, plan, telemetry, result.start_s).items():
            print(f"  {agent}: RMS {100 * e['rms_m']:.1f} cm from the trace, largest {100 * e['max_m']:.1f} cm")
    return 0 if result.completed else 1


def _energy(args) -> int:
    from mset_env.hardware.battery import VbatLogError, compare_with_model, estimate_log

    try:
        comparison = compare_with_model(estimate_log(args.log))
    except VbatLogError as exc:
        print(f"mset energy: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(comparison.as_dict(), indent=2) if args.json else comparison.table())
    return 0


def _epos(args) -> int:
    from mset_env.baselines.epos_io import EposFileError, run_config

    if args.seed is not None and not args.numpy_rng:
        print("mset epos: --seed seeds the --numpy-rng mode; the Java mode uses the Java tool's seeds",
              file=sys.stderr)
        return 2
    try:
        result, out = run_config(args.conf, args.out, java_compat=not args.numpy_rng,
                                 seed=args.seed or 0)
    except (EposFileError, ValueError) as exc:
        print(f"mset epos: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mset epos: cannot write the outputs ({exc})", file=sys.stderr)
        return 2
    s, t, n = result.selections.shape
    print(f"I-EPOS: {n} agents, {t} iterations, {s} simulation(s); final global cost "
          f"{result.global_cost[:, -1].mean():.6g} (mean over simulations)")
    print(f"outputs in {out}")
    return 0


def _presets():
    from mset_env.bench import PRESETS

    return PRESETS


def _bench_config(args):
    """The sweep of ``mset bench``: the preset, then the ``--config`` file's settings, then the
    options. The file's settings (an error names the file) and the options are checked one by one,
    then the whole sweep (its number of runs), as :class:`mset_env.bench.SweepConfig` checks a
    Python caller's."""
    from dataclasses import asdict

    from mset_env.bench import PRESETS, SweepConfig, check_settings, read_config_file, seed_models

    settings = asdict(PRESETS[args.preset])
    if args.config is not None:
        settings.update(read_config_file(args.config))
    options = {"methods": args.methods, "drones": args.drones, "maps": args.maps, "seeds": args.seeds,
               "missions": args.missions, "action_mode": args.action_mode, "max_cycles": args.max_cycles}
    options = {k: v for k, v in options.items() if v is not None}
    if "methods" in options:  # a folder of training seeds flies each seed's model
        options["methods"] = [m for method in options["methods"] for m in seed_models(method)]
    if args.env:
        options["env"] = {**settings["env"], **_env_options(args)}
    settings.update(check_settings(options))
    try:
        config = SweepConfig.from_dict(settings)
    except ValueError as exc:  # every setting is valid: the sweep as a whole is refused (its size)
        raise ValueError(f"{args.config}: {exc}" if args.config is not None else str(exc)) from None
    return config


def _warn_bare_count(maps: str | None, what: str) -> None:
    """A deprecation warning on stderr for ``--maps N`` (a bare count, read as maps 0 to N-1),
    naming both spellings and what the sweep will run."""
    text = (maps or "").strip()
    if text.isdigit():
        count = int(text)
        print(f"mset bench: warning: --maps {text} is read as a count, maps 0-{count - 1} ({what}); a bare count "
              f"is deprecated and will go: write --maps 0-{count - 1} for these maps, or --maps {count}-{count} "
              f"for map {count} alone", file=sys.stderr)


def _bench(args) -> int:
    from mset_env import bench

    if args.preset == "mset-results":
        return _mset_results(args)
    if args.out is None:
        args.out = "mset-bench"
    try:
        if not args.out:  # Path("") would be the working directory
            raise ValueError("--out is an empty path; name the sweep's folder")
        config = _bench_config(args)
        bench.check_config(config, trust=args.trust_model, insist=args.insist)  # unknown methods, mismatched models
    except (ValueError, TypeError) as exc:
        print(f"mset bench: {exc}", file=sys.stderr)
        return 2
    _warn_bare_count(args.maps, f"{config.n_runs} runs")  # once the sweep is sure to start
    return _sweep_and_report("bench", config, Path(args.out), workers=args.workers, use_ray=args.ray,
                             ray_address=args.address, trust=args.trust_model, insist=args.insist)


_MSET_RESULTS_OPTIONS = ("maps", "drones", "out", "workers")


def _mset_results(args) -> int:
    """``mset bench --preset mset-results``: M-SET's pipeline at plan level (no physics), its table
    beside M-SET's committed means."""
    from mset_env import bench, mset_results

    refused = [f"--{name.replace('_', '-')}" for name in ("config", "methods", "seeds", "missions", "action_mode",
                                                           "max_cycles", "env", "address")
               if getattr(args, name) is not None]
    refused += [f"--{name.replace('_', '-')}" for name in ("trust_model", "insist", "ray") if getattr(args, name)]
    try:
        if refused:
            raise ValueError(f"--preset mset-results runs M-SET's own methods at plan level on its random maps; "
                             f"it takes only --maps, --drones, --out and --workers, not {', '.join(refused)}")
        if args.out == "":
            raise ValueError("--out is an empty path; name the sweep's folder")
        settings = {}
        if args.maps is not None:
            settings["maps"] = bench.parse_maps(args.maps)
            _warn_bare_count(args.maps, f"{len(settings['maps'])} maps per size and drone count")
        if args.drones is not None:
            settings["drones"] = tuple(args.drones)
        config = mset_results.MsetResultsConfig(**settings)
    except (ValueError, TypeError) as exc:
        print(f"mset bench: {exc}", file=sys.stderr)
        return 2
    out = Path("mset-results" if args.out is None else args.out)
    cases = len(config.cases())
    print(f"mset-results: {cases} maps x drone counts ({len(config.sizes)} sizes, N {', '.join(map(str, config.drones))}, "
          f"{len(config.maps)} maps), each with none / CA / PF at plan level ({config.constants.describe()}); "
          f"about {max(1, round(cases * 0.3 / (args.workers or os.cpu_count() or 1) / 60))} min "
          f"(0.3 s per map and drone count on one core of this project's benchmark machine)", file=sys.stderr)
    start = time.perf_counter()
    rows, code = _kept_on_interrupt("bench", out, "maps", lambda: mset_results.run(config, out, workers=args.workers))
    if code:
        return code
    print(mset_results.main_text(rows))
    print(f"table in {out / 'mset-results.md'}, figure in {out / 'mset-results.png'}")
    print(f"{len(rows)} rows in {out} ({time.perf_counter() - start:.1f} s this time)")
    return 0


def _kept_on_interrupt(command: str, out: Path, what: str, sweep):
    """``(sweep(), 0)``, or ``(None, status)`` after one line on stderr: 2 for a busy or unwritable
    folder, an I/O error or a failing run (a ``RuntimeError``), 130 when interrupted (the finished
    ``what`` are kept in the folder's ``runs.jsonl``)."""
    try:
        return sweep(), 0
    except RuntimeError as exc:  # OutputError, SweepBusyError, RunError, a missing Ray
        print(f"mset {command}: {exc}", file=sys.stderr)
        return None, 2
    except KeyboardInterrupt:
        print(f"mset {command}: interrupted; the finished {what} are kept in {out / 'runs.jsonl'} (rerun to resume)",
              file=sys.stderr)
        return None, 130


def _sweep_and_report(command: str, config, out: Path, **options) -> int:
    """Run the sweep into ``out`` (its summary and figures included) and print the table; a busy or
    unwritable folder, an I/O error or a failing run is one line on stderr and exit status 2."""
    from mset_env import bench

    start = time.perf_counter()
    rows, code = _kept_on_interrupt(command, out, "runs", lambda: bench.sweep(config, out, report=True, **options))
    if code:
        return code
    _report_sweep(rows, out, time.perf_counter() - start)
    return 0


def _report_sweep(rows, out: Path, elapsed: float) -> None:
    from mset_env import bench

    print(bench.summary_text(rows))
    planned = bench.planned_markdown(rows)
    if planned:
        print("\nPlanned view (M-SET's scores of the plans, means):\n" + planned)
    seeds = bench.interval_markdown(rows)
    if seeds:
        print("\nMeans with 95 % intervals across training seeds and maps:\n" + seeds)
    for mission in sorted({r["mission"] for r in rows}):
        print(f"figure in {bench.figure_path(out, mission)}")
        if any(r["mission"] == mission and r.get("planned_mismatch_pct") is not None for r in rows):
            print(f"planned-view figure in {bench.figure_path(out, mission, 'planned')}")
    print(f"{len(rows)} runs in {out} ({elapsed:.1f} s this time)")


def _demo(args) -> int:
    import mset_env
    from mset_env import bench
    from mset_env.policies.policy import make_policy
    from mset_env.files import remove_temporaries
    from mset_env.envs.render import Recording
    from mset_env.policies.rollout import run_episode

    code = _sweep_and_report("demo", bench.PRESETS["quick"], args.out, workers=args.workers)
    if code or args.no_animation:
        return code
    env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=1, render_mode="rgb_array")
    env.unwrapped.render_label = "epos-pf"
    recording = Recording()
    run_episode(env, make_policy("epos-pf"), seed=1,
                on_step=lambda e, _: recording.add(e.render(), e.unwrapped.world.time_s))
    env.close()
    path = args.out / "epos-pf.gif"
    remove_temporaries(args.out, [path.name])  # left by a demo killed while writing its animation
    try:
        recording.save(path)
    except OSError as exc:
        print(f"mset demo: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"EPOS-PF animation in {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
