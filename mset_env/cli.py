"""The ``mset`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["main"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mset", description="M-SET drone-swarm sensing environments")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="fly a mission on the embedded testbed and show the report")
    demo.add_argument("--drones", type=_positive_int, default=4, help="number of drones (default 4)")
    demo.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    demo.add_argument("--out", type=Path, default=Path("mset-demo"),
                      help="folder for the animation and report (default ./mset-demo)")
    demo.add_argument("--no-animation", action="store_true", help="skip the GIF")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    run = sub.add_parser("run", help="fly one mission with a policy and print its report")
    run.add_argument("--mission", default="testbed",
                     help="built-in name (testbed, grid5x5, grid5x5-gaussian, ...) or an M-SET mission CSV")
    run.add_argument("--mission-seed", type=int, default=None, help="seed of generated requirements")
    run.add_argument("--drones", type=_positive_int, default=4)
    run.add_argument("--policy", default="epos-pf",
                     help="epos, epos-ca, epos-pf, greedy-pf, random, module:factory or a model path")
    run.add_argument("--seed", type=int, default=0, help="episode and planning seed")
    run.add_argument("--plans", type=Path, default=None, help="fly an M-SET waypoint plan file instead of planning")
    run.add_argument("--render", type=Path, default=None, help="write an animation (.gif or .mp4)")
    run.add_argument("--record", type=Path, default=None, help="write the episode trace as JSON")
    run.add_argument("--json", action="store_true", help="print the report as JSON")
    epos = sub.add_parser("epos", help="run I-EPOS on a Java EPOS configuration (drop-in replacement)")
    epos.add_argument("conf", type=Path, help="an epos.properties file; its dataset folder lies beside it")
    epos.add_argument("--out", type=Path, default=None,
                      help="output folder (default: output/ beside the configuration)")
    epos.add_argument("--numpy-rng", action="store_true",
                      help="use the default mode (NumPy RNG, documented goal scaling) instead of "
                           "reproducing the Java program exactly")
    ids = sub.add_parser("ids", help="list the registered environment ids")
    ids.add_argument("--gymnasium", action="store_true", help="list the centralised Gymnasium ids")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.command == "demo":
        return _demo(args)
    if args.command == "epos":
        return _epos(args)
    if args.command == "run":
        return _run(args)
    if args.command == "ids":
        import mset_env

        for name in (mset_env.gymnasium_ids() if args.gymnasium else mset_env.pettingzoo_ids()):
            print(name)
        return 0
    return 2  # pragma: no cover - argparse enforces the sub-command


class SweepScript:
    """The demo's waypoint script: each drone commits to the unclaimed cell with the most unmet
    requirement per metre of flight, hovers until that cell is met, and returns to its pad when no
    cell is left. It reads only the observations and the public mission."""

    def __init__(self, env) -> None:
        self.env = env
        self.target: dict[str, int | None] = dict.fromkeys(env.possible_agents)

    def __call__(self, obs: dict[str, np.ndarray]) -> dict[str, int]:
        env = self.env
        mission = env.mission
        m = mission.n_cells
        xmin, ymin, xmax, ymax = mission.arena
        half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
        centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        actions = {}
        for a, o in obs.items():
            sensed = o[11 + m:11 + 2 * m]
            k = self.target[a]
            if k is not None and sensed[k] < 1.0:
                actions[a] = k + 1
                continue
            taken = {t for b, t in self.target.items() if b != a and t is not None}
            free = [c for c in np.flatnonzero(sensed < 1.0) if c not in taken]
            if not free:
                self.target[a] = None
                actions[a] = m + 1
                continue
            pos = o[0:2] * half + centre
            dist = np.linalg.norm(mission.cell_centres[free] - pos, axis=1) + 0.1
            need = (1.0 - sensed[free]) * mission.requirements[free]
            k = int(free[int(np.argmax(need / dist))])
            self.target[a] = k
            actions[a] = k + 1
        return actions


def _run(args) -> int:
    import mset_env
    from mset_env.baselines.planned import MsetPlanError
    from mset_env.baselines.policy import make_policy
    from mset_env.render import save_animation

    try:
        env = mset_env.parallel_env(args.mission, n_drones=args.drones, mission_seed=args.mission_seed,
                                    render_mode="rgb_array" if args.render else None)
        kwargs = {"plans": str(args.plans)} if args.plans else {}
        policy = make_policy(args.policy, **kwargs)
        obs, _ = env.reset(seed=args.seed)
        policy.reset(env, seed=args.seed)
    except (ValueError, MsetPlanError, TypeError) as exc:
        print(f"mset run: {exc}", file=sys.stderr)
        return 2
    frames = [env.render()] if args.render else []
    trace = [] if args.record else None
    report = None
    while env.agents:
        actions = policy.act(obs)
        if trace is not None:
            trace.append(_trace_row(env, actions))
        obs, _, _, _, infos = env.step(actions)
        if args.render and env.num_cycles % 5 == 0:
            frames.append(env.render())
        for info in infos.values():
            report = info.get("report", report)
    if args.record:
        trace.append(_trace_row(env, None))
        args.record.write_text(json.dumps({"mission": env.mission.name, "dt_s": env.config.dt_s,
                                           "agents": env.possible_agents, "policy": str(args.policy),
                                           "seed": args.seed, "steps": trace, "report": report.to_dict()}))
    print(report.to_json(indent=2) if args.json else report.as_table())
    if args.render:
        print(f"animation in {save_animation(frames, args.render, fps=20)}")
    if args.record:
        print(f"trace in {args.record}")
    env.close()
    return 0


def _trace_row(env, actions) -> dict:
    w = env.unwrapped.world
    return {"t": round(w.time_s, 6), "position": w.pos.round(6).tolist(), "velocity": w.vel.round(6).tolist(),
            "landed": w.landed.tolist(), "sensing_s": w.sensing_by_drone_s.round(6).tolist(),
            "battery": w.battery_fraction.round(6).tolist(),
            "action": None if actions is None else {a: np.asarray(v).tolist() for a, v in actions.items()}}


def _epos(args) -> int:
    from mset_env.baselines.epos_io import EposFileError, run_config

    try:
        result, out = run_config(args.conf, args.out, java_compat=not args.numpy_rng)
    except (EposFileError, ValueError) as exc:
        print(f"mset epos: {exc}", file=sys.stderr)
        return 2
    s, t, n = result.selections.shape
    print(f"I-EPOS: {n} agents, {t} iterations, {s} simulation(s); final global cost "
          f"{result.global_cost[:, -1].mean():.6g} (mean over simulations)")
    print(f"outputs in {out}")
    return 0


def _demo(args) -> int:
    import mset_env
    from mset_env.render import save_animation

    render_mode = None if args.no_animation else "rgb_array"
    env = mset_env.parallel_env("testbed", n_drones=args.drones, action_mode="waypoint",
                                render_mode=render_mode)
    obs, _ = env.reset(seed=args.seed)
    script = SweepScript(env)
    frames = [env.render()] if render_mode else []
    start = time.perf_counter()
    report = None
    while env.agents:
        obs, _, _, _, infos = env.step(script(obs))
        if render_mode and env.num_cycles % 5 == 0:
            frames.append(env.render())
        for info in infos.values():
            report = info.get("report", report)
    elapsed = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(report.to_json(indent=2))
    if args.json:
        print(report.to_json(indent=2))
    else:
        print(report.as_table())
        print(f"\nsimulated {report.duration_s:.1f} s in {elapsed:.2f} s wall time; "
              f"report in {args.out / 'report.json'}")
    if frames:
        path = save_animation(frames, args.out / "demo.gif", fps=20)
        print(f"animation in {path}")
    env.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
