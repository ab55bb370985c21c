"""``mset bench --preset mset-results``: M-SET's committed results tables, rebuilt at plan level.

M-SET's ``experiments/results/0.25 with pf improvements/`` (added by its commit 06bfca0) holds one
row per random map, drone count and method for its 2x3 and 3x3 maps: 40 maps for each of
N = 1, 2, 3, 4, 5, 6, 8, 10, 12, 16, methods ``no_ca`` (none), ``basic_ca`` (its scheduling, CA)
and ``pf_ca`` (its potential fields, PF), all scored on the planned paths. This preset runs the
same pipeline on M-SET's random maps (:func:`~mset_env.missions.mset_random`, maps 0-39 by default):
M-SET's plan generator, its selection, its CA and PF on the plans, at the constants of those
results (:data:`~mset_env.baselines.mset_flights.PAPER_ERA`), scored in the planned view. No
physics is flown.

It writes, in its folder: ``runs.jsonl`` (one line per map, drone count and method, kept across
reruns: a rerun of the same settings skips the finished maps), ``mset-results.csv`` (those rows),
``mset-results.md`` (the table beside M-SET's committed means, with the differences),
``mset-results.json`` (the table and the settings) and ``mset-results.png`` (M-SET's figures:
drones against sensing mismatch, risk of collision and collisions, with M-SET's means dashed).

The checks the table reports: a "none" row's mean mismatch is *close* when within 10 points or
15 % (whichever is larger) of M-SET's committed mean; a CA row *over-senses* when its mean
mismatch is above the "none" row's.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from mset_env.baselines.mset_flights import (PAPER_ERA, MsetConstants, mset_potential_fields, mset_schedule,
                                             mset_stops, planned_mismatch_pct, planned_stats)
from mset_env.baselines.mset_plans import generate_mset_plans, mset_selection
from mset_env.bench import OutputError, _end_with_parent, _prepare_folder, _sweep_lock
from mset_env.progress import Progress
from mset_env.files import atomic_output, open_output
from mset_env.missions import mset_random
from mset_env.sim.checks import check_count

__all__ = ["MsetResultsConfig", "committed_means", "run_case", "run", "summary", "summary_markdown", "plot",
           "SIZES", "DRONES", "METHODS", "CLOSE_POINTS", "CLOSE_FRACTION"]

SIZES = ("2x3", "3x3")
DRONES = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16)
METHODS = ("none", "ca", "pf")
CLOSE_POINTS, CLOSE_FRACTION = 10.0, 0.15  # a "none" row is close within max(10 points, 15 %)
_NAMES = ("mset-results.csv", "mset-results.md", "mset-results.json", "mset-results.png")
_COLUMNS = ("size", "n_drones", "map", "method", "mismatch_pct", "risk", "collisions", "cross", "parallel",
            "destination_occupied", "flight_distance_m", "collision_distance_m", "flight_s", "hover_s", "flights",
            "avoidance_steps", "resolved")


@dataclass(frozen=True)
class MsetResultsConfig:
    """What the preset runs: map sizes (``"RxC"``), drone counts, map seeds, M-SET's constants."""

    sizes: tuple[str, ...] = SIZES
    drones: tuple[int, ...] = DRONES
    maps: tuple[int, ...] = tuple(range(40))
    constants: MsetConstants = field(default=PAPER_ERA)

    def __post_init__(self) -> None:
        for size in self.sizes:
            rows, _, cols = str(size).partition("x")
            if not (rows.isdigit() and cols.isdigit() and int(rows) >= 1 and int(cols) >= 1):
                raise ValueError(f"mset-results: a map size is RxC (e.g. 2x3), got {size!r}")
        if not self.drones or not self.maps:
            raise ValueError(f"mset-results: no drone counts or no maps (drones {self.drones!r}, maps {self.maps!r})")
        for n in self.drones:
            check_count("mset-results: drone counts", n, 1, 256)
        for m in self.maps:
            check_count("mset-results: maps", m, 0)

    def cases(self) -> list[tuple[str, int, int]]:
        return [(size, n, m) for size in self.sizes for n in self.drones for m in self.maps]

    def digest(self) -> str:
        text = json.dumps(asdict(self.constants), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@functools.cache
def committed_means() -> dict:
    """M-SET's committed means (``mset_env/data/mset_committed_results.json``, made by
    ``scripts/mset_committed_means.py``): ``{"commit", "tables": {size: {"file", "added_by",
    "rows": [{"method", "n_drones", "maps", "mismatch_pct", "risk", "collisions", ...}]}}}``, read
    once per process (do not modify it)."""
    return json.loads(resources.files("mset_env").joinpath("data/mset_committed_results.json").read_text())


def run_case(size: str, n_drones: int, map_id: int, constants: MsetConstants = PAPER_ERA) -> list[dict]:
    """One map and drone count through M-SET's pipeline: one row per method (planned view)."""
    rows, _, cols = size.partition("x")
    mission = mset_random(int(rows), int(cols), seed=map_id)
    plan_set = generate_mset_plans(mission, n_drones, seed=map_id)
    stops = mset_stops(mission, plan_set, mset_selection(plan_set, mission.required_s))
    scheduled, ca = mset_schedule(stops, constants)
    fields, pf = mset_potential_fields(stops, constants, seed=map_id)
    out = []
    for method, plans, steps, resolved in (("none", stops, 0, True), ("ca", scheduled, ca["iterations"], ca["resolved"]),
                                           ("pf", fields, pf["steps"], pf["finished"] == n_drones)):
        stats = planned_stats(plans, constants)
        out.append({"size": size, "n_drones": n_drones, "map": map_id, "method": method,
                    "mismatch_pct": planned_mismatch_pct(mission, plans), **{k: stats[k] for k in _COLUMNS if k in stats},
                    "avoidance_steps": steps, "resolved": bool(resolved)})
    return out


def _run_chunk(cases: list[tuple[str, int, int]], constants: MsetConstants) -> list[tuple[str, list[dict]]]:
    return [(_key(case), run_case(*case, constants)) for case in cases]


def _key(case: tuple[str, int, int]) -> str:
    size, n, m = case
    return f"{size}|{n}|{m}"


def run(config: MsetResultsConfig, out_dir: str | os.PathLike, *, workers: int | None = None,
        progress: bool = True) -> list[dict]:
    """Run the preset into ``out_dir`` (resuming its finished maps) and write its table and figure;
    returns every row."""
    out = Path(out_dir)
    _prepare_folder(out)
    with _sweep_lock(out):
        store = out / "runs.jsonl"
        done = _read_store(store, config.digest())
        todo = [case for case in config.cases() if _key(case) not in done]
        bar = Progress(len(config.cases()), len(config.cases()) - len(todo), desc="mset-results", unit="runs") \
            if progress else None
        try:
            with open_output(store, "a") as handle:
                if store.stat().st_size and not store.read_bytes().endswith(b"\n"):
                    handle.write("\n")  # end the line a killed run left torn, so the next one stands alone
                for key, rows in _execute(todo, config.constants, workers or os.cpu_count() or 1):
                    handle.write(json.dumps({"key": key, "digest": config.digest(), "rows": rows}) + "\n")
                    handle.flush()
                    done[key] = rows
                    if bar:
                        bar.update()
        except OSError as exc:
            raise OutputError(f"{store}: cannot record the finished maps: {exc.strerror or exc}") from None
        except BaseException:
            if bar:
                bar.close()
            raise
        if bar:
            bar.close()
        rows = [row for case in config.cases() for row in done[_key(case)]]
        _write_outputs(out, rows, config)
    return rows


def _execute(todo: list[tuple[str, int, int]], constants: MsetConstants, workers: int):
    """Finished ``(key, rows)`` as they come: in this process for one worker, else in ``workers``
    processes, two cases at a time (the largest swarms first)."""
    if not todo:
        return
    if workers <= 1:
        for case in todo:
            yield _key(case), run_case(*case, constants)
        return
    import concurrent.futures as cf
    import multiprocessing

    # small chunks: an interrupted run waits for the chunks already running (a few seconds)
    chunks = [todo[i:i + 2] for i in range(0, len(todo), 2)]
    chunks.sort(key=lambda chunk: -chunk[0][1])  # the largest swarms (the slowest) first
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(chunks)),
                                  mp_context=multiprocessing.get_context("spawn"), initializer=_end_with_parent)
    try:
        futures = [pool.submit(_run_chunk, chunk, constants) for chunk in chunks]
        for future in cf.as_completed(futures):
            yield from future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _read_store(path: Path, digest: str) -> dict[str, list[dict]]:
    """The finished maps of ``runs.jsonl`` made with these constants (a torn last line, left by a
    killed run, is ignored and its map run again)."""
    done: dict[str, list[dict]] = {}
    if not path.exists():
        return done
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise OutputError(f"{path}: cannot read the finished maps: {exc.strerror or exc}") from None
    for line in lines:
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and entry.get("digest") == digest and isinstance(entry.get("rows"), list):
            done[str(entry.get("key"))] = entry["rows"]
    return done


# ------------------------------------------------------------------ the table

def summary(rows: list[dict]) -> list[dict]:
    """Per map size, method and drone count: our means, M-SET's committed means, the difference
    and the checks (``close`` for "none" rows, ``over_senses`` for CA rows)."""
    committed = {(size, r["method"], r["n_drones"]): r for size, table in committed_means()["tables"].items()
                 for r in table["rows"]}
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["size"], row["method"], row["n_drones"]), []).append(row)
    ours = {key: {k: float(np.mean([r[k] for r in group])) for k in ("mismatch_pct", "risk", "collisions")}
            | {"maps": len(group)} for key, group in groups.items()}
    out = []
    for (size, method, n), mean in sorted(ours.items(), key=lambda kv: (kv[0][0], METHODS.index(kv[0][1]), kv[0][2])):
        theirs = committed.get((size, method, n))
        entry = {"size": size, "method": method, "n_drones": n, **mean,
                 "mset_mismatch_pct": theirs["mismatch_pct"] if theirs else None,
                 "mset_risk": theirs["risk"] if theirs else None,
                 "mset_collisions": theirs["collisions"] if theirs else None}
        if theirs:
            entry["difference"] = mean["mismatch_pct"] - theirs["mismatch_pct"]
            entry["tolerance"] = max(CLOSE_POINTS, CLOSE_FRACTION * theirs["mismatch_pct"])
            if method == "none":
                entry["close"] = abs(entry["difference"]) <= entry["tolerance"]
        none = ours.get((size, "none", n))
        if method == "ca" and none and n >= 2:
            entry["over_senses"] = mean["mismatch_pct"] > none["mismatch_pct"]
        out.append(entry)
    return out


def summary_markdown(table: list[dict]) -> str:
    """The table: one line per map size, method and drone count."""
    lines = ["| map | method | N | maps | mismatch % | M-SET | difference | check | risk | M-SET | collisions | M-SET |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def num(value, digits=1):
        return "-" if value is None else f"{value:.{digits}f}"

    for e in table:
        if "close" in e:
            check = f"close (within {e['tolerance']:.1f})" if e["close"] else f"NOT close (> {e['tolerance']:.1f})"
        elif "over_senses" in e:
            check = "over-senses" if e["over_senses"] else "does NOT over-sense"
        else:
            check = ""
        diff = "-" if e.get("difference") is None else f"{e['difference']:+.1f}"
        lines.append(f"| {e['size']} | {e['method']} | {e['n_drones']} | {e['maps']} | {num(e['mismatch_pct'])} | "
                     f"{num(e['mset_mismatch_pct'])} | {diff} | {check} | {num(e['risk'], 3)} | "
                     f"{num(e['mset_risk'], 3)} | {num(e['collisions'], 2)} | {num(e['mset_collisions'], 2)} |")
    return "\n".join(lines)


def _write_outputs(out: Path, rows: list[dict], config: MsetResultsConfig) -> None:
    table = summary(rows)
    committed = committed_means()
    try:
        with atomic_output(out / "mset-results.csv") as path:
            with open(path, "w") as handle:
                handle.write(",".join(_COLUMNS) + "\n")
                for row in rows:
                    handle.write(",".join(str(row[k]) for k in _COLUMNS) + "\n")
        with atomic_output(out / "mset-results.md") as path:
            path.write_text(f"M-SET's results tables rebuilt at plan level ({config.constants.describe()}), beside "
                            f"M-SET's committed means (commit {committed['commit'][:7]}, "
                            f"{committed['tables'][SIZES[0]]['file'].rpartition('/')[0]}/).\n\n"
                            + summary_markdown(table) + "\n")
        with atomic_output(out / "mset-results.json") as path:
            path.write_text(json.dumps({"config": {"sizes": list(config.sizes), "drones": list(config.drones),
                                                   "maps": list(config.maps), "constants": asdict(config.constants)},
                                        "mset_commit": committed["commit"], "table": table}, indent=1) + "\n")
        plot(rows, out / "mset-results.png", table)
    except OSError as exc:
        raise OutputError(f"{out}: cannot write the results: {exc.strerror or exc}") from None


def plot(rows: list[dict], path: str | os.PathLike, table: list[dict] | None = None) -> Path:
    """M-SET's figures: drones against mean sensing mismatch, risk of collision and collisions,
    one row of panels per map size, one line per method, M-SET's committed means dashed
    (``table``: the rows' :func:`summary`, when the caller has it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = summary(rows) if table is None else table
    sizes = sorted({e["size"] for e in table})
    panels = (("mismatch_pct", "mset_mismatch_pct", "sensing mismatch (%)"), ("risk", "mset_risk", "risk of collision"),
              ("collisions", "mset_collisions", "collisions per mission"))
    colours = {"none": "tab:blue", "ca": "tab:orange", "pf": "tab:green"}
    fig, axes = plt.subplots(len(sizes), 3, figsize=(13, 3.6 * len(sizes)), squeeze=False)
    for r, size in enumerate(sizes):
        for c, (ours, theirs, label) in enumerate(panels):
            ax = axes[r][c]
            for method in METHODS:
                entries = [e for e in table if e["size"] == size and e["method"] == method]
                if not entries:
                    continue
                n = [e["n_drones"] for e in entries]
                ax.plot(n, [e[ours] for e in entries], "o-", color=colours[method], label=f"{method} (this run)")
                if any(e[theirs] is not None for e in entries):
                    ax.plot(n, [np.nan if e[theirs] is None else e[theirs] for e in entries], "--", color=colours[method],
                            alpha=0.7, label=f"{method} (M-SET's committed)")
            ax.set_xlabel("drones")
            ax.set_ylabel(label)
            ax.set_title(f"random {size}")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    with atomic_output(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out


def main_text(rows: list[dict]) -> str:
    """What ``mset bench --preset mset-results`` prints."""
    table = summary(rows)
    close = [e for e in table if "close" in e]
    over = [e for e in table if "over_senses" in e]
    return (summary_markdown(table) + f"\n\n'none' rows close to M-SET's committed means: "
            f"{sum(e['close'] for e in close)}/{len(close)}; CA rows over-sensing: {sum(e['over_senses'] for e in over)}/"
            f"{len(over)}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use: mset bench --preset mset-results")
