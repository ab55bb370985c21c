"""The benchmark: methods x numbers of drones x maps x seeds, resumable, on processes or Ray.

A sweep is a list of runs, each ``(method, mission, n_drones, map, seed)``: the mission with the
map's seeded requirements (``mission_seed=map``), flown once by the method with the episode seed
``seed * 100003 + map``. Every finished run is appended at once to ``runs.jsonl`` in the output
folder (one JSON object per line, flushed and synced), so an interrupted sweep loses nothing; a
rerun skips the runs already there and the results table never holds a run twice. At the end the
runs are written as ``results.csv`` (and ``results.parquet`` when pyarrow is installed) with one
row per run and the whole report flattened, ``provenance.json`` (package version, git revision,
configuration, seeds, machine), the paper's four-panel figure and a summary table.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

__all__ = ["SweepConfig", "PRESETS", "Run", "RunError", "plan_runs", "run_one", "check_config", "sweep", "load_results",
           "summary_rows", "summary_markdown", "plot_figure"]

METHODS = ("epos", "epos-ca", "epos-pf", "greedy-pf")


@dataclass(frozen=True)
class SweepConfig:
    """What to run. ``missions`` are mission names (see :func:`mset_env.missions.resolve_mission`)."""

    methods: tuple[str, ...] = METHODS
    drones: tuple[int, ...] = (1, 2, 3, 4)
    maps: tuple[int, ...] = tuple(range(40))
    seeds: tuple[int, ...] = (0,)
    missions: tuple[str, ...] = ("testbed",)
    max_cycles: int | None = None
    action_mode: str = "velocity"
    env: dict = field(default_factory=dict)  # more keyword arguments of parallel_env

    @classmethod
    def from_dict(cls, data: dict) -> "SweepConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown sweep setting(s) {sorted(unknown)}; known: {sorted(known)}")
        out = {}
        for key, value in data.items():
            if key == "maps" and isinstance(value, int):
                value = range(value)
            out[key] = value if key in ("max_cycles", "action_mode", "env") else tuple(value) if not isinstance(value, str) else (value,)
        return cls(**out)


PRESETS = {
    "paper": SweepConfig(),
    "quick": SweepConfig(drones=(2, 4), maps=tuple(range(5))),
    "large": SweepConfig(drones=(16, 64), maps=tuple(range(5)),
                         missions=("grid5x5-traffic", "grid10x10-traffic")),
}


@dataclass(frozen=True, order=True)
class Run:
    method: str
    mission: str
    n_drones: int
    map: int
    seed: int
    max_cycles: int | None = field(default=None, compare=False)
    action_mode: str = field(default="velocity", compare=False)
    env: dict = field(default_factory=dict, compare=False)

    @property
    def key(self) -> str:
        key = f"{self.method}|{self.mission}|{self.n_drones}|{self.map}|{self.seed}"
        if self.action_mode != "velocity":
            key += f"|{self.action_mode}"
        if self.env:
            key += "|" + json.dumps(self.env, sort_keys=True)
        return key

    @property
    def episode_seed(self) -> int:
        return self.seed * 100003 + self.map


def plan_runs(config: SweepConfig) -> list[Run]:
    return [Run(m, mission, n, k, s, config.max_cycles, config.action_mode, dict(config.env)) for mission in config.missions for n in config.drones
            for m in config.methods for k in config.maps for s in config.seeds]


def _sweep_env(mission: str, n_drones: int, mission_seed: int | None, max_cycles: int | None,
               action_mode: str, env: dict):
    """The env every run of a sweep flies in."""
    import mset_env

    return mset_env.parallel_env(mission, n_drones=n_drones, mission_seed=mission_seed, max_cycles=max_cycles,
                                 action_mode=action_mode, **env)


def run_one(run: Run) -> dict:
    """Fly one run and return its result row (the run's fields plus the flattened report)."""
    from mset_env.baselines.policy import make_policy
    from mset_env.rollout import run_episode

    start = time.perf_counter()
    env = _sweep_env(run.mission, run.n_drones, run.map, run.max_cycles, run.action_mode, run.env)
    report = run_episode(env, make_policy(run.method), seed=run.episode_seed)
    env.close()
    row = {"key": run.key, "method": run.method, "mission": run.mission, "n_drones": run.n_drones,
           "map": run.map, "seed": run.seed, "action_mode": run.action_mode,
           "team_return": round(env.unwrapped.team_return, 6),
           "wall_s": round(time.perf_counter() - start, 3)}
    flat = report.to_dict()
    flat.pop("n_drones", None)
    row.update({f"report_{k}" if k in row else k: v for k, v in flat.items()})
    return row


def _read_jsonl(path: Path) -> dict[str, dict]:
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    with path.open("r", encoding="utf-8") as handle:
        for line in handle:
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut off by an interruption: that run is redone
            done[row["key"]] = row
    return done


class _Progress:
    def __init__(self, total: int, already: int, stream=sys.stderr) -> None:
        self.total, self.done, self.stream = total, already, stream
        self.start = time.perf_counter()
        self.show()

    def step(self) -> None:
        self.done += 1
        self.show()

    def show(self) -> None:
        if not self.total:
            return
        frac = self.done / self.total
        bar = "#" * int(30 * frac)
        elapsed = time.perf_counter() - self.start
        self.stream.write(f"\r[{bar:<30}] {self.done}/{self.total} runs, {elapsed:.0f} s")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def sweep(config: SweepConfig, out_dir: str | os.PathLike, *, workers: int | None = None, use_ray: bool = False,
          ray_address: str | None = None, progress: bool = True, limit: int | None = None) -> list[dict]:
    """Run every run of ``config`` not yet in ``out_dir/runs.jsonl``; write the results.

    Args:
        workers: local processes (default: the machine's cores); 1 runs in this process.
        use_ray: run as Ray tasks, on ``ray_address`` (a cluster) or a local Ray.
        limit: stop after this many new runs (the rest are left for a rerun).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = out / "runs.jsonl"
    done = _read_jsonl(store)
    runs = plan_runs(config)
    missing = [r for r in runs if r.key not in done]
    todo = missing if limit is None else missing[:limit]
    bar = _Progress(len(runs), len(runs) - len(missing)) if progress else None
    with store.open("a", encoding="utf-8") as handle:
        def keep(row: dict) -> None:
            handle.write(json.dumps(row) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
            done[row["key"]] = row
            if bar:
                bar.step()

        try:
            if use_ray:
                _run_ray(todo, keep, ray_address)
            elif (workers or os.cpu_count() or 1) <= 1 or len(todo) <= 1:
                for run in todo:
                    keep(_run_named(run))
            else:
                _run_processes(todo, keep, workers or os.cpu_count() or 1)
        finally:  # the finished runs are written even when one run fails
            rows = [done[r.key] for r in runs if r.key in done]
            _write_results(out, rows, config)
    return rows


class RunError(RuntimeError):
    """A run of the sweep failed; the message names the run."""


def _run_named(run: Run) -> dict:
    try:
        return run_one(run)
    except Exception as exc:  # noqa: BLE001 - re-raised with the run's name
        raise RunError(f"run {run.key} failed: {type(exc).__name__}: {exc}") from exc


def check_config(config: SweepConfig) -> None:
    """Raise ``ValueError`` before any run starts if a method is unknown or cannot fly the sweep's
    env (e.g. a trained model whose observation or action space differs)."""
    from mset_env.baselines.policy import make_policy

    for mission in config.missions:
        n = min(config.drones)
        try:
            env = _sweep_env(mission, n, config.maps[0] if config.maps else None, config.max_cycles,
                             config.action_mode, config.env)
        except TypeError as exc:
            raise ValueError(f"sweep env settings {config.env}: {exc}") from None
        for method in config.methods:
            policy = make_policy(method)
            env.reset(seed=0)
            try:
                policy.reset(env, seed=0)
            except ValueError as exc:
                raise ValueError(f"method {method!r} cannot fly {mission} with {n} drones in "
                                 f"{config.action_mode} mode: {exc}") from None
        env.close()


def _run_processes(todo, keep, workers: int) -> None:
    import concurrent.futures as cf
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(_run_named, run) for run in todo]
        for future in cf.as_completed(futures):
            keep(future.result())


def _run_ray(todo, keep, address: str | None) -> None:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--ray needs Ray: pip install 'mset-env[ray]'") from exc
    started = False
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        started = True
    try:
        task = ray.remote(_run_named)
        pending = [task.remote(run) for run in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                keep(ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def _write_results(out: Path, rows: list[dict], config: SweepConfig) -> None:
    rows = sorted(rows, key=lambda r: (r["mission"], r["method"], r["n_drones"], r["map"], r["seed"]))
    columns: list[str] = []
    for row in rows:
        for k in row:
            if k not in columns:
                columns.append(k)
    with (out / "results.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        pass
    else:
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
        pq.write_table(table, out / "results.parquet")
    (out / "provenance.json").write_text(json.dumps(_provenance(config, len(rows)), indent=2))


def _provenance(config: SweepConfig, n_rows: int) -> dict:
    import gymnasium
    import pettingzoo
    import pymunk

    import mset_env

    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(mset_env.__file__).parent, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        rev = None
    return {
        "package": "mset-env", "version": mset_env.__version__, "git_revision": rev,
        "config": dataclasses.asdict(config), "runs": n_rows,
        "episode_seed": "seed * 100003 + map",
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor(), "cpus": os.cpu_count()},
        "libraries": {"numpy": np.__version__, "pymunk": pymunk.version, "gymnasium": gymnasium.__version__,
                      "pettingzoo": pettingzoo.__version__},
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def load_results(out_dir: str | os.PathLike) -> list[dict]:
    """The rows of a sweep folder (from ``runs.jsonl``)."""
    return list(_read_jsonl(Path(out_dir) / "runs.jsonl").values())


# ----------------------------------------------------------------------------- tables and figures

_SUMMARY = [("energy_j", "energy (J)", "{:.0f}"), ("risk_ratio", "risk ratio", "{:.4f}"),
            ("risk_events_total", "risk events", "{:.1f}"), ("contacts", "contacts", "{:.1f}"),
            ("mismatch_rss", "mismatch RSS", "{:.4f}"), ("mismatch_pct", "mismatch %", "{:.1f}"),
            ("distance_m", "distance (m)", "{:.2f}"), ("team_return", "team return", "{:.2f}"),
            ("completed", "completed", "{:.0%}")]


def summary_rows(rows: Iterable[dict]) -> list[list[str]]:
    """Medians per (mission, method, N) (completion as a share)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["mission"], r["method"], int(r["n_drones"])), []).append(r)
    table = []
    for (mission, method, n), rs in sorted(groups.items(), key=lambda g: (g[0][0], g[0][2], METHODS.index(g[0][1]) if g[0][1] in METHODS else 99, g[0][1])):
        line = [mission, method, str(n), str(len(rs))]
        for key, _, fmt in _SUMMARY:
            values = np.array([float(r.get(key, np.nan)) for r in rs])  # older runs lack team_return
            line.append(fmt.format(values.mean() if key == "completed" else np.nanmedian(values))
                        if not np.isnan(values).all() else "-")
        table.append(line)
    return table


def _header() -> list[str]:
    return ["mission", "method", "N", "runs"] + [label for _, label, _ in _SUMMARY]


def summary_text(rows) -> str:
    table = [_header()] + summary_rows(rows)
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return "\n".join("  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     for row in table)


def summary_markdown(rows) -> str:
    header = _header()
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in summary_rows(rows)]
    return "\n".join(lines)


def plot_figure(rows: Iterable[dict], path: str | os.PathLike, mission: str | None = None) -> Path:
    """The paper's four panels versus N: total energy, risk of collisions, collision types (for
    the largest N), sensing mismatch; medians with the interquartile range."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows = [r for r in rows if mission is None or r["mission"] == mission]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)] + sorted(
        {r["method"] for r in rows} - set(METHODS))
    ns = sorted({int(r["n_drones"]) for r in rows})
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    panels = [(axes[0, 0], "energy_j", "total energy (J)"), (axes[0, 1], "risk_ratio", "risk of collisions"),
              (axes[1, 1], "mismatch_rss", "sensing mismatch (RSS)")]
    for ax, key, label in panels:
        for method in methods:
            med, lo, hi = [], [], []
            for n in ns:
                v = np.array([float(r[key]) for r in rows if r["method"] == method and int(r["n_drones"]) == n])
                med.append(np.median(v) if len(v) else np.nan)
                lo.append(np.percentile(v, 25) if len(v) else np.nan)
                hi.append(np.percentile(v, 75) if len(v) else np.nan)
            ax.plot(ns, med, marker="o", label=method)
            ax.fill_between(ns, lo, hi, alpha=0.2)
        ax.set_xlabel("number of drones")
        ax.set_ylabel(label)
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    ax = axes[1, 0]
    kinds = ["cross", "parallel", "destination_occupied", "multi"]
    n_top = ns[-1]
    width = 0.8 / max(len(methods), 1)
    for k, method in enumerate(methods):
        rs = [r for r in rows if r["method"] == method and int(r["n_drones"]) == n_top]
        means = [np.mean([float(r[f"risk_events_{kind}"]) for r in rs]) if rs else 0 for kind in kinds]
        ax.bar(np.arange(len(kinds)) + k * width, means, width, label=method)
    ax.set_xticks(np.arange(len(kinds)) + width * (len(methods) - 1) / 2)
    ax.set_xticklabels(["cross", "parallel", "dest. occupied", "multi"])
    ax.set_ylabel(f"risk events per mission (N = {n_top})")
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"mset-env benchmark{' - ' + mission if mission else ''}: medians, shaded 25-75 %")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
