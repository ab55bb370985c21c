"""M-SET's committed results tables, reduced to their means per map size, method and drone count.

    python scripts/mset_committed_means.py --mset PATH/TO/M-SET.git [--commit REV]

Reads ``experiments/results/0.25 with pf improvements/random_{2x3,3x3}_results.csv`` from a git
checkout of github.com/TDI-Lab/M-SET (at ``REV``, default its head) and writes
``mset_env/data/mset_committed_results.json``, which ``mset bench --preset mset-results`` prints
beside its own means. M-SET's method names: ``no_ca`` (none), ``basic_ca`` (its scheduling, CA),
``pf_ca`` (its potential fields, PF).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import subprocess
from collections import defaultdict
from pathlib import Path

FOLDER = "experiments/results/0.25 with pf improvements"
SIZES = ("2x3", "3x3")
METHODS = {"no_ca": "none", "basic_ca": "ca", "pf_ca": "pf"}
COLUMNS = {"mismatch_pct": "Sensing Mismatch %", "risk": "Risk of Collision", "collisions": "Total Collisions",
           "cross": "Cross Collisions", "parallel": "Parallel Collisions",
           "destination_occupied": "Dest. Occupied Collisions", "hover_s": "Total Hover Duration",
           "flight_distance_m": "Total Flights Distance"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mset", type=Path, required=True, help="a git checkout (or bare repository) of M-SET")
    parser.add_argument("--commit", default="HEAD")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "mset_env" / "data"
                        / "mset_committed_results.json")
    args = parser.parse_args()
    git = ["git", "-C", str(args.mset)]
    commit = subprocess.run([*git, "rev-parse", args.commit], capture_output=True, text=True, check=True).stdout.strip()
    tables = {}
    for size in SIZES:
        path = f"{FOLDER}/random_{size}_results.csv"
        text = subprocess.run([*git, "show", f"{commit}:{path}"], capture_output=True, text=True, check=True).stdout
        added = subprocess.run([*git, "log", "--format=%H", "--diff-filter=A", "-1", commit, "--", path],
                               capture_output=True, text=True, check=True).stdout.strip()
        sums: dict = defaultdict(lambda: defaultdict(list))
        for row in csv.DictReader(io.StringIO(text)):
            if row["Strategy"] in METHODS:
                key = (METHODS[row["Strategy"]], int(row["n_drones"]))
                for name, column in COLUMNS.items():
                    sums[key][name].append(float(row[column]))
        tables[size] = {"file": path, "added_by": added, "rows": [
            {"method": method, "n_drones": n, "maps": len(values["mismatch_pct"]),
             **{name: sum(v) / len(v) for name, v in values.items()}}
            for (method, n), values in sorted(sums.items(), key=lambda kv: (kv[0][1], kv[0][0]))]}
    data = {"source": "github.com/TDI-Lab/M-SET", "commit": commit, "script": "scripts/mset_committed_means.py",
            "note": "means over M-SET's rows (40 random maps per drone count); methods none = no_ca, "
                    "ca = basic_ca, pf = pf_ca", "tables": tables}
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"{sum(len(t['rows']) for t in tables.values())} rows written to {args.out}")


if __name__ == "__main__":
    main()
