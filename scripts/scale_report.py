"""The swarm-scale sweep's table and figures, from a finished ``mset bench --preset scale`` folder.

    python scripts/scale_report.py SWEEP_FOLDER [--figures docs] [--mset-results DIR]

Prints the "Swarm scale" table of docs/fidelity.md (means over the maps of each map size and N: mismatch of
the four methods, EPOS-PF / EPOS, completion, EPOS-PF's contacts, risk ratios) and writes one
four-panel figure per map size, ``scale-<R>x<C>.png`` (mismatch, risk ratio, contacts and completion
against N). With ``--mset-results``, a folder of M-SET's own committed results
(``random_<R>x<C>_results.csv``, e.g. its ``experiments/results/0.25 with pf improvements``), it
prints M-SET's means for the same map sizes and N beside ours (M-SET scores its runs on planned
paths; see docs/fidelity.md).
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mset_env.bench import load_results  # noqa: E402

METHODS = ("epos", "epos-ca", "epos-pf", "greedy-pf")
LABELS = {"epos": "EPOS", "epos-ca": "EPOS-CA", "epos-pf": "EPOS-PF", "greedy-pf": "Greedy-PF"}
MSET_STRATEGIES = {"epos": "no_ca", "epos-ca": "basic_ca", "epos-pf": "pf_ca"}  # M-SET's names


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path, help="a finished `mset bench --preset scale` folder")
    parser.add_argument("--figures", type=Path, default=None, help="write scale-<R>x<C>.png here")
    parser.add_argument("--mset-results", type=Path, default=None,
                        help="a folder of M-SET's random_<R>x<C>_results.csv to compare with")
    return parser.parse_args()


def size_of(mission: str) -> str:
    match = re.fullmatch(r"mset-random(\d+x\d+)", mission)
    if match is None:
        raise SystemExit(f"{mission!r} is not one of M-SET's random map families (mset-random<R>x<C>)")
    return match.group(1)


def _area(size: str) -> int:
    rows, cols = map(int, size.split("x"))
    return rows * cols


def group(rows: list[dict]) -> dict[tuple[str, int], dict[str, list[dict]]]:
    """``(map size, N) -> method -> rows``, each complete group having the same maps per method."""
    out: dict[tuple[str, int], dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        out[(size_of(row["mission"]), int(row["n_drones"]))][row["method"]].append(row)
    for key, by_method in out.items():
        maps = {m: sorted(r["map"] for r in by_method[m]) for m in METHODS}
        if len({tuple(v) for v in maps.values()}) != 1 or not maps["epos"]:
            raise SystemExit(f"{key}: the methods did not fly the same maps ({maps}); finish the sweep first")
    return out


def mean(rows: list[dict], key: str) -> float:
    return statistics.fmean(float(r[key]) for r in rows)


def completed_pct(rows: list[dict]) -> float:
    return 100.0 * sum(bool(r["completed"]) for r in rows) / len(rows)


def table(groups) -> str:
    lines = ["| map | N | maps | EPOS | EPOS-CA | EPOS-PF | Greedy-PF | PF / EPOS | completed (EPOS, CA, PF, "
             "Greedy-PF) | PF contacts | risk ratio EPOS / CA / PF |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for (size, n) in sorted(groups, key=lambda k: (_area(k[0]), k[0], k[1])):
        g = groups[(size, n)]
        mis = {m: mean(g[m], "mismatch_pct") for m in METHODS}
        done = " / ".join(f"{completed_pct(g[m]):.0f}%" for m in METHODS)
        risk = " / ".join(f"{mean(g[m], 'risk_ratio'):.4f}" for m in ("epos", "epos-ca", "epos-pf"))
        ratio = mis["epos-pf"] / mis["epos"] if mis["epos"] > 0 else float("nan")
        lines.append(f"| {size} | {n} | {len(g['epos'])} | " + " | ".join(f"{mis[m]:.1f}" for m in METHODS)
                     + f" | {ratio:.2f}x | {done} | {sum(int(r['contacts']) for r in g['epos-pf'])} | {risk} |")
    return "\n".join(lines)


def mset_table(groups, folder: Path) -> str:
    """M-SET's committed means (mismatch %, risk of collision) for our map sizes and N."""
    lines = ["| map | N | M-SET maps | M-SET EPOS | M-SET EPOS-CA | M-SET EPOS-PF | ours EPOS | ours EPOS-CA | ours EPOS-PF |",
             "|---|---|---|---|---|---|---|---|---|"]
    for size in sorted({s for s, _ in groups}, key=lambda s: (_area(s), s)):
        path = folder / f"random_{size}_results.csv"
        if not path.is_file():
            continue
        theirs: dict[tuple[str, int], list[float]] = defaultdict(list)
        with path.open(newline="") as handle:
            for row in csv.DictReader(handle):
                if row.get("Strategy"):
                    theirs[(row["Strategy"], int(row["n_drones"]))].append(float(row["Sensing Mismatch %"]))
        for (s, n) in sorted(k for k in groups if k[0] == size):
            if not theirs.get(("no_ca", n)):
                continue
            ours = groups[(s, n)]
            lines.append(f"| {size} | {n} | {len(theirs[('no_ca', n)])} | "
                         + " | ".join(f"{statistics.fmean(theirs[(MSET_STRATEGIES[m], n)]):.1f}" for m in MSET_STRATEGIES)
                         + " | " + " | ".join(f"{mean(ours[m], 'mismatch_pct'):.1f}" for m in MSET_STRATEGIES) + " |")
    return "\n".join(lines)


def figures(groups, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for size in sorted({s for s, _ in groups}, key=lambda s: (_area(s), s)):
        ns = sorted(n for s, n in groups if s == size)
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
        panels = (("mismatch % (mean)", lambda g: mean(g, "mismatch_pct")),
                  ("risk ratio (mean)", lambda g: mean(g, "risk_ratio")),
                  ("contacts (total)", lambda g: sum(int(r["contacts"]) for r in g)),
                  ("completed %", completed_pct))
        for ax, (title, value) in zip(axes, panels):
            for m in METHODS:
                ax.plot(ns, [value(groups[(size, n)][m]) for n in ns], marker="o", label=LABELS[m])
            ax.set_title(title)
            ax.set_xlabel("drones N")
            ax.set_xticks(ns)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"mset-random{size}: M-SET's scale sweep (mset bench --preset scale), means over the maps")
        fig.tight_layout()
        path = out / f"scale-{size}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def main() -> None:
    args = parse_args()
    rows = load_results(args.sweep)
    if not rows:
        raise SystemExit(f"{args.sweep}: no results")
    groups = group(rows)
    print(table(groups))
    wall = sum(float(r["wall_s"]) for r in rows)
    print(f"\n{len(rows)} missions; their own run times add up to {wall / 60:.1f} min")
    if args.mset_results is not None:
        print()
        print(mset_table(groups, args.mset_results))
    if args.figures is not None:
        for path in figures(groups, args.figures):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
