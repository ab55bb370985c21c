"""Golden plans: run M-SET's own plan generator (its Python) on M-SET random maps, offline.

    python scripts/mset_golden_plans.py --mset PATH/TO/M-SET --commit HASH [--out FILE]

``PATH/TO/M-SET`` is a checkout of github.com/TDI-Lab/M-SET (its ``path_generation`` package; the
EPOS jar is not needed). The checkout is copied to a scratch folder and left unchanged. M-SET's
code needs pandas, scipy and networkx.

For each case (2x3 and 3x3 maps ``mset_random(rows, cols, seed=map_seed)``, 1, 2 and 4 drones) the
script writes the map as an M-SET mission file, seeds Python's ``random`` with the plan seed, runs
M-SET's ``PlanGenerator`` and records every drone's candidate plans (cost, hover vector, tour) in
file order; for one drone it runs M-SET's whole ``PathGenerator`` (EPOS skipped, plan 0 taken) and
records the selected plan as M-SET's flight stops (``[[x, y], wait]``, its ``Input_Parser``).
For two and four drones (M-SET's EPOS jar is not run: the selection is the package's
``mset_selection``), M-SET's own code turns the selected plans into stops and scores them: its
offline collision statistics, its sensing mismatch, and its scheduling avoidance (the stops after
it and their statistics) and its potential fields (the stops after them, their noise from
``numpy.random.seed(map_seed)``, and their statistics), with its constants set to those of its
committed results (0.25 m, 0.25 s, 1 m/s; ``PAPER_ERA``).

networkx breaks ties in its greedy tour by a set's iteration order, which depends on string
hashing, so the script runs M-SET's code with ``PYTHONHASHSEED=0`` (re-running itself when the
variable differs) and records the value; ``tests/test_mset_plans.py`` compares
``plans="mset"`` with ``tie_break="python-set"`` under the same value.
"""

from __future__ import annotations

import argparse
import configparser
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HASH_SEED = "0"
SIZES = ((2, 3), (3, 3))
MAP_SEEDS = tuple(range(10))
DRONES = (1, 2, 4)


def _mission_csv(mission, path: Path) -> None:
    rows = ["type,id,x,y,z,value"]
    for c, ((x, y), value) in enumerate(zip(mission.cell_centres, mission.requirements)):
        rows.append(f"SENSE,{c},{x:g},{y:g},1,{value:g}")
    for b, (x, y) in enumerate(mission.bases, start=1):
        rows.append(f"BASE,{b},{x:g},{y:g},0,0")
    path.write_text("\n".join(rows) + "\n")


def _properties(name: str, mission_file: Path, n_drones: int, power) -> str:
    config = configparser.ConfigParser()
    config.optionxform = str
    config["global"] = {"MissionName": name, "MissionFile": str(mission_file), "NumberOfDrones": str(n_drones)}
    config["path_generation"] = {"NumberOfPlans": "8", "PathMode": "normal"}
    config["drone"] = {"BatteryCapacity": str(power.battery_j), "BodyMass": str(power.body_kg),
                       "BatteryMass": str(power.battery_kg), "NumberOfRotors": str(power.rotors),
                       "RotorDiameter": str(power.rotor_diameter_m), "ProjectedBodyArea": str(power.body_area_m2),
                       "ProjectedBatteryArea": str(power.battery_area_m2),
                       "PowerEfficiency": str(power.efficiency), "GroundSpeed": str(power.ground_speed_mps),
                       "AirSpeed": str(power.air_speed_mps)}
    config["environment"] = {"AirDensity": str(power.air_density)}
    config["epos"] = {key: "0" for key in (
        "NumberOfSimulations", "IterationsPerSimulation", "NumberOfChildren", "Shuffle", "ShuffleFile",
        "NumberOfWeights", "WeightsString", "behaviours", "agentsBehaviourPath", "constraint",
        "constraintPlansPath", "constraintCostsPath", "strategy", "periodically.reorganizationPeriod",
        "convergence.memorizationOffset", "globalCost.reductionThreshold", "strategy.reorganizationSeed",
        "globalCostFunction", "scaling", "localCostFunction", "EPOSstdout", "EPOSstderr")}
    from io import StringIO
    out = StringIO()
    config.write(out)
    return out.getvalue()


def _read_plans(folder: Path, n_drones: int) -> list[list[dict]]:
    drones = []
    for i in range(n_drones):
        plans = (folder / f"agent_{i}.plans").read_text().splitlines()
        paths = (folder / f"agent_{i}.paths").read_text().splitlines()
        mine = []
        for plan, path in zip(plans, paths):
            cost, vector = plan.split(":")
            tour = path.split(",")
            mine.append({"cost": float(cost), "hover_s": [float(v) for v in vector.split(",")],
                         "tour": [int(n) for n in tour[1:-1]], "base": tour[0]})
        drones.append(mine)
    return drones


def _msets_scoring():
    """M-SET's conversion, scoring and scheduling of selected plans, at PAPER_ERA's constants."""
    import contextlib
    import copy
    import importlib
    import io

    import numpy as np

    from mset_env.baselines.mset_flights import PAPER_ERA
    from mset_env.baselines.mset_plans import generate_mset_plans, mset_selection

    constants = {"SPEED": PAPER_ERA.speed_mps, "TIME_STEP": PAPER_ERA.time_step_s,
                 "MINIMUM_DISTANCE": PAPER_ERA.min_distance_m, "COLLISION_AVOIDANCE_LIMIT": PAPER_ERA.ca_limit}
    constants["DISTANCE_STEP"] = constants["SPEED"] * constants["TIME_STEP"]
    constants["TIME_DELAY"] = constants["MINIMUM_DISTANCE"] / constants["SPEED"] + constants["TIME_STEP"]
    constants["PARALLEL_CA_ORTH_DIST"] = constants["MINIMUM_DISTANCE"] * 1.5
    # M-SET's modules copy the constants with `from ... import *` (and into default arguments) when
    # imported: set them in Swarm_Constants first, then import the rest, then set them there too
    for name in ("Swarm_Constants", "Flight", "Drone", "Basic_Collision_Avoidance", "Offline_Collision_Stats",
                 "Potential_Fields_Collision_Avoidance", "Swarm_Control"):
        module = importlib.import_module(f"cdca.src.{name}")
        for key, value in constants.items():
            if hasattr(module, key):
                setattr(module, key, value)
    from cdca.src.Basic_Collision_Avoidance import Basic_Collision_Avoidance
    assert Basic_Collision_Avoidance.get_orthogonal_point.__defaults__ == (constants["PARALLEL_CA_ORTH_DIST"],), \
        "M-SET's Basic_Collision_Avoidance was imported before its constants were set"
    from cdca.src.Input_Parser import Input_Parser
    from cdca.src.Potential_Fields_Collision_Avoidance import Potential_Fields_Collision_Avoidance
    from cdca.src.Swarm_Control import Swarm_Control
    from experiments.MeasureSensing import MeasureSensing

    def score(generator, folder, mission, mission_file, n_drones, map_seed):
        ours = generate_mset_plans(mission, n_drones, seed=1000 * map_seed + n_drones)
        chosen = [int(k) for k in mset_selection(ours, mission.requirements)]
        raw = []
        for i, k in enumerate(chosen):
            cost, vector = (folder / f"agent_{i}.plans").read_text().splitlines()[k].split(":")
            path = (folder / f"agent_{i}.paths").read_text().splitlines()[k - 1].split(",")
            raw.append((float(cost), [float(v) for v in vector.split(",")], path))
        stops = Input_Parser(generator.convert_data_to_table(raw)).parsed_input
        sensing = MeasureSensing(str(mission_file))
        plain = Swarm_Control(copy.deepcopy(stops), Basic_Collision_Avoidance())
        scheduled = Swarm_Control(copy.deepcopy(stops), Basic_Collision_Avoidance())
        scheduled.detect_potential_collisions()
        fields = Swarm_Control(copy.deepcopy(stops), Potential_Fields_Collision_Avoidance())
        np.random.seed(map_seed)  # M-SET's potential fields draw their noise from NumPy's global generator
        with contextlib.redirect_stdout(io.StringIO()):
            fields.detect_potential_collisions()
        return {"selected": chosen, "stops": stops,
                "stats": plain.get_offline_collision_stats(), "mismatch_pct": sensing.measure_sensing(stops),
                "ca_stops": scheduled.plans, "ca_stats": scheduled.get_offline_collision_stats(),
                "ca_mismatch_pct": sensing.measure_sensing(scheduled.plans),
                "pf_noise_seed": map_seed, "pf_stops": fields.plans, "pf_stats": fields.get_offline_collision_stats()}

    return score


def run(mset: Path, commit: str, out: Path) -> None:
    from mset_env.baselines.mset_plans import MSET_EXPERIMENTS
    from mset_env.missions import mset_random

    scratch = Path(tempfile.mkdtemp(prefix="mset-golden-"))
    try:
        root = scratch / "M-SET"
        shutil.copytree(mset, root, ignore=shutil.ignore_patterns(".git", "*.jar", "output", "datasets"))
        sys.path.insert(0, str(root))
        os.chdir(root)
        from cdca.src.Input_Parser import Input_Parser  # noqa: E402 (M-SET's code)
        from path_generation.PathGenerator import PathGenerator  # noqa: E402
        scoring = _msets_scoring()

        cases = []
        for rows, cols in SIZES:
            for map_seed in MAP_SEEDS:
                mission = mset_random(rows, cols, seed=map_seed)
                for n_drones in DRONES:
                    plan_seed = 1000 * map_seed + n_drones
                    name = f"golden_{rows}x{cols}_{map_seed}_{n_drones}"
                    mission_file = root / "examples" / f"{name}.csv"
                    mission_file.parent.mkdir(exist_ok=True)
                    _mission_csv(mission, mission_file)
                    (root / "drone_sense.properties").write_text(
                        _properties(name, mission_file, n_drones, MSET_EXPERIMENTS))
                    generator = PathGenerator()
                    random.seed(plan_seed)
                    case = {"rows": rows, "cols": cols, "map_seed": map_seed, "n_drones": n_drones,
                            "plan_seed": plan_seed, "requirements": mission.requirements.tolist()}
                    if n_drones == 1:
                        table = generator.generate_paths()
                        assert table is not None, f"{name}: M-SET's path generation failed"
                        case["selected_stops"] = Input_Parser(table).parsed_input
                    else:
                        assert generator.generation_manager.generate_paths() == 0, f"{name}: plan generation failed"
                    folder = root / "path_generation" / "PlanGeneration" / "datasets" / name
                    case["plans"] = _read_plans(folder, n_drones)
                    if n_drones > 1:
                        case.update(scoring(generator, folder, mission, mission_file, n_drones, map_seed))
                    cases.append(case)
        golden = {"source": "M-SET's path_generation (github.com/TDI-Lab/M-SET)", "commit": commit,
                  "script": "scripts/mset_golden_plans.py", "PYTHONHASHSEED": HASH_SEED,
                  "power": {k: getattr(MSET_EXPERIMENTS, k) for k in MSET_EXPERIMENTS.__dataclass_fields__},
                  "n_plans": 8, "path_mode": "normal",
                  "constants": {"speed_mps": 1.0, "time_step_s": 0.25, "min_distance_m": 0.25, "ca_limit": 200},
                  "cases": cases}
        out.write_text(json.dumps(golden, indent=1) + "\n")
        print(f"{len(cases)} cases written to {out}")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mset", type=Path, required=True, help="a checkout of M-SET")
    parser.add_argument("--commit", required=True, help="the M-SET commit of that checkout")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent
                        / "tests" / "data" / "mset_golden_plans.json", help="the JSON written")
    args = parser.parse_args()
    if os.environ.get("PYTHONHASHSEED") != HASH_SEED:
        env = dict(os.environ, PYTHONHASHSEED=HASH_SEED)
        sys.exit(subprocess.call([sys.executable, *sys.argv], env=env))
    run(args.mset.resolve(), args.commit, args.out.resolve())


if __name__ == "__main__":
    main()
