"""The Java EPOS file formats: plan files, goal files, ``epos.properties`` and the output CSVs.

- Plan file ``agent_<i>.plans``: one plan per line, ``score:v1,v2,...,vd`` (plan index = 0-based
  line number).
- Goal (target) file: one comma-separated line of d values.
- ``epos.properties``: ``key=value`` lines (``#`` comments, optional quotes and spaces); the
  dataset lives in ``datasets/<dataset>/`` beside it (or ``dataset/`` for a single case).
- Outputs, as the Java tool writes them: ``global-cost.csv``, ``local-cost.csv``,
  ``unfairness.csv``, ``global-complex-cost.csv`` (``Iteration,Mean,Stdev,Run-0..``),
  ``selected-plans.csv`` (``Run,Iteration,agent-0..``), ``global-response.csv``
  (``Run,Iteration,dim-0..``, first row ``-1,-1,<goal>`` when there is a goal) and
  ``termination.csv`` (``Run,Terminal Iteration``).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .costs import GLOBAL_COSTS, SCALINGS
from .epos import EposResult, solve

__all__ = ["EposFileError", "read_plans", "write_plans", "read_goal", "write_goal", "EposConfig",
           "read_config", "write_outputs", "run_config", "java_double"]


class EposFileError(ValueError):
    """An EPOS input could not be read; the message names the file, line and problem."""


def _read_text(path: Path) -> str:
    """The file's text; a missing, unreadable or non-UTF-8 file is an :class:`EposFileError`
    naming the file (and the line of the first bad byte)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise EposFileError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        lineno = data.count(b"\n", 0, exc.start) + 1
        raise EposFileError(f"{path}:{lineno}: not UTF-8 text (byte 0x{data[exc.start]:02x}); "
                            f"is it a binary file?") from None


def read_plans(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """One agent's plans: ``(vectors (P, d), scores (P,))``."""
    path = Path(path)
    vectors, scores = [], []
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        score_text, sep, values_text = text.partition(":")
        if not sep:
            raise EposFileError(f"{path}:{lineno}: expected 'score:v1,v2,...'")
        if not values_text.strip():
            raise EposFileError(f"{path}:{lineno}: no values after the score (expected 'score:v1,v2,...')")
        try:
            score = float(score_text)
            values = [float(v) for v in values_text.split(",")]
        except ValueError:
            bad = next(v for v in [score_text, *values_text.split(",")] if not _is_float(v))
            raise EposFileError(f"{path}:{lineno}: value {bad.strip()!r} is not a number") from None
        if not (math.isfinite(score) and all(math.isfinite(v) for v in values)):
            raise EposFileError(f"{path}:{lineno}: a value is NaN or infinite")
        if vectors and len(values) != len(vectors[0]):
            raise EposFileError(f"{path}:{lineno}: {len(values)} values, expected {len(vectors[0])}")
        vectors.append(values)
        scores.append(score)
    if not vectors:
        raise EposFileError(f"{path}: no plan in the file")
    return np.asarray(vectors), np.asarray(scores)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def write_plans(path: str | os.PathLike, vectors: np.ndarray, scores: np.ndarray | None = None) -> None:
    """Write one agent's plans (scores default to 0)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    scores = np.zeros(len(vectors)) if scores is None else np.asarray(scores, dtype=np.float64)
    lines = [f"{java_double(s)}:" + ",".join(java_double(v) for v in vec) for s, vec in zip(scores, vectors)]
    Path(path).write_text("\n".join(lines) + "\n")


def read_goal(path: str | os.PathLike) -> np.ndarray:
    """The goal (target) signal: the first non-empty line's comma-separated values, ``(d,)``."""
    path = Path(path)
    lines = _read_text(path).splitlines()
    lineno = next((i for i, line in enumerate(lines, start=1) if line.strip()), None)
    if lineno is None:
        raise EposFileError(f"{path}: the goal file is empty")
    fields = lines[lineno - 1].split(",")
    try:
        goal = np.asarray([float(v) for v in fields])
    except ValueError:
        bad = next(v for v in fields if not _is_float(v))
        raise EposFileError(f"{path}:{lineno}: value {bad.strip()!r} is not a number") from None
    if not np.all(np.isfinite(goal)):
        raise EposFileError(f"{path}:{lineno}: a value is NaN or infinite")
    return goal


def write_goal(path: str | os.PathLike, goal: np.ndarray) -> None:
    Path(path).write_text(",".join(java_double(v) for v in np.asarray(goal, dtype=np.float64)) + "\n")


@dataclass
class EposConfig:
    """The settings of an ``epos.properties`` file that I-EPOS uses, with the Java defaults."""

    dataset_dir: Path
    num_agents: int
    num_plans: int
    plan_dim: int
    num_iterations: int = 20
    num_simulations: int = 1
    num_children: int = 2
    alpha: float = 0.0
    beta: float = 0.0
    global_cost: str = "VAR"
    local_cost: str = "INDEX"
    scaling: str = "MIN-MAX"
    goal_path: Path | None = None
    dataset: str = ""


_LOCAL_NAMES = {"INDEX": "INDEX", "DISC": "DISC", "COST": "DISC", "PREF": "PREF"}


_COUNTS = {"numAgents": None, "numPlans": None, "planDim": None, "numIterations": 20,
           "numSimulations": 1, "numChildren": 2}
"""Counts an ``epos.properties`` may set (each an integer >= 1), with the Java defaults (None:
taken from the dataset)."""


def read_config(path: str | os.PathLike) -> EposConfig:
    """Parse an ``epos.properties`` and locate its dataset and goal files.

    Raises:
        EposFileError: naming the file, the line and the setting, e.g. a count that is not an
            integer >= 1, weights outside ``0 <= alpha, beta, alpha + beta <= 1``, an unknown cost
            or scaling, or a dataset folder that is not there.
    """
    path = Path(path)
    props: dict[str, tuple[str, int]] = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key, sep, value = stripped.partition("=")
        if not sep:
            continue
        props[key.strip()] = (value.strip().strip('"').strip(), lineno)

    def at(key: str) -> str:
        return f"{path}:{props[key][1]}" if key in props else str(path)

    def get(key: str, default: str) -> str:
        return props[key][0] if key in props else default

    def count(key: str) -> int | None:
        if key not in props:
            return _COUNTS[key]
        value = props[key][0]
        if not re.fullmatch(r"\+?[0-9]+", value) or int(value) < 1:
            raise EposFileError(f"{at(key)}: {key} = {value!r} must be an integer >= 1")
        return int(value)

    counts = {key: count(key) for key in _COUNTS}
    dataset = get("dataset", "")
    base = path.parent
    candidates = [base / "datasets" / dataset, base / "dataset", base / dataset] if dataset else [base / "dataset"]
    dataset_dir = next((c for c in candidates if c.is_dir()), None)
    if dataset_dir is None:
        raise EposFileError(f"{at('dataset')}: dataset folder not found (looked in "
                            f"{', '.join(str(c) for c in candidates)})")
    weights = get("weightsString", "0.0,0.0")
    try:
        alpha, beta = (float(w) for w in weights.split(","))
    except ValueError:
        raise EposFileError(f"{at('weightsString')}: weightsString {weights!r} must be 'alpha,beta'") from None
    if not (0 <= alpha <= 1 and 0 <= beta <= 1 and alpha + beta <= 1):
        raise EposFileError(f"{at('weightsString')}: weightsString {weights!r} needs 0 <= alpha, beta "
                            f"and alpha + beta <= 1")
    names = {}
    for key, default, known in (("globalCostFunction", "VAR", GLOBAL_COSTS), ("scaling", "MIN-MAX", SCALINGS),
                                ("localCostFunction", "INDEX", tuple(_LOCAL_NAMES))):
        names[key] = get(key, default).upper()
        if names[key] not in known:
            raise EposFileError(f"{at(key)}: unknown {key} {names[key]!r} ({', '.join(known)})")
    goal_setting = get("goalSignalPath", "default")
    goal_path = None
    if goal_setting and goal_setting != "default":
        goal_path = Path(goal_setting) if os.path.isabs(goal_setting) else base / goal_setting
    else:
        targets = sorted(dataset_dir.glob("*.target"))
        named = [t for t in targets if t.name == "goal.target"]
        if named:
            goal_path = named[0]
    n_files = len(list(dataset_dir.glob("agent_*.plans")))
    if n_files == 0:
        raise EposFileError(f"{dataset_dir}: no agent_<i>.plans file")
    # As the Java tool does, numAgents beyond the files found is reduced to the files found.
    num_agents = min(counts["numAgents"] or n_files, n_files)
    return EposConfig(
        dataset_dir=dataset_dir, dataset=dataset, num_agents=num_agents,
        num_plans=counts["numPlans"] or 0, plan_dim=counts["planDim"] or 0,
        num_iterations=counts["numIterations"], num_simulations=counts["numSimulations"],
        num_children=counts["numChildren"], alpha=alpha, beta=beta,
        global_cost=names["globalCostFunction"], local_cost=_LOCAL_NAMES[names["localCostFunction"]],
        scaling=names["scaling"], goal_path=goal_path,
    )


def load_dataset(cfg: EposConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(plans (N, P, d), scores (N, P), goal or None)`` for a config."""
    vectors, scores = [], []
    for i in range(cfg.num_agents):
        file = cfg.dataset_dir / f"agent_{i}.plans"
        v, s = read_plans(file)
        if cfg.num_plans:
            v, s = v[:cfg.num_plans], s[:cfg.num_plans]
        if cfg.plan_dim and v.shape[1] != cfg.plan_dim:
            raise EposFileError(f"{file}: plans have {v.shape[1]} dimensions, planDim is {cfg.plan_dim}")
        if vectors and v.shape != vectors[0].shape:
            raise EposFileError(f"{file}: {len(v)} plans of {v.shape[1]} values, but agent_0.plans has "
                                f"{len(vectors[0])} of {vectors[0].shape[1]}; every agent needs as many "
                                f"plans (numPlans = {cfg.num_plans or 'all'}) of the same dimension")
        vectors.append(v)
        scores.append(s)
    goal = read_goal(cfg.goal_path) if cfg.goal_path is not None else None
    if goal is not None and len(goal) != vectors[0].shape[1]:
        raise EposFileError(f"{cfg.goal_path}: {len(goal)} values, but the plans have "
                            f"{vectors[0].shape[1]} dimensions")
    return np.stack(vectors), np.stack(scores), goal


def run_config(path: str | os.PathLike, out_dir: str | os.PathLike | None = None,
               java_compat: bool = True) -> tuple[EposResult, Path]:
    """What ``mset epos CONF`` does: read the config and dataset, solve, write the outputs."""
    cfg = read_config(path)
    plans, scores, goal = load_dataset(cfg)
    result = solve(plans, goal, iterations=cfg.num_iterations, children=cfg.num_children,
                   alpha=cfg.alpha, beta=cfg.beta, cost=cfg.global_cost, scaling=cfg.scaling,
                   simulations=cfg.num_simulations, java_compat=java_compat, scores=scores,
                   local_cost=cfg.local_cost)
    out = Path(out_dir) if out_dir is not None else Path(path).parent / "output"
    write_outputs(out, result, goal)
    return result, out


def java_double(x: float) -> str:
    """``Double.toString``: decimal for 1e-3 <= |x| < 1e7, else ``d.dddE±n``."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    if x == 0:
        return "-0.0" if math.copysign(1, x) < 0 else "0.0"
    text = repr(x)
    if 1e-3 <= abs(x) < 1e7:
        if "e" in text or "E" in text:
            text = format(x, "f").rstrip("0")
        return text if "." in text else text + ".0"
    mantissa, _, exponent = repr(x).lower().partition("e")
    if not exponent:  # repr chose positional notation; get the shortest digits in scientific
        mantissa, _, exponent = format(x, ".16e").partition("e")
        mantissa = repr(float(mantissa))
    if "." not in mantissa:
        mantissa += ".0"
    return f"{mantissa}E{int(exponent)}"


def _stats_rows(values: np.ndarray) -> list[str]:
    """``Iteration,Mean,Stdev,Run-0..`` rows: values (S, T)."""
    rows = []
    for t in range(values.shape[1]):
        col = values[:, t]
        mean = float(np.mean(col))
        std = float(np.sqrt(np.mean((col - mean) ** 2)))
        rows.append(",".join([str(t), java_double(mean), java_double(std), *map(java_double, col)]))
    return rows


def write_outputs(out_dir: str | os.PathLike, result: EposResult, goal: np.ndarray | None = None) -> Path:
    """Write the Java tool's output CSVs for a result into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s, t, n = result.selections.shape
    runs = ",".join(f"Run-{k}" for k in range(s))
    for name, values in (("global-cost", result.global_cost), ("local-cost", result.local_cost),
                         ("unfairness", result.unfairness),
                         ("global-complex-cost", result.complex_cost)):
        (out / f"{name}.csv").write_text("\n".join([f"Iteration,Mean,Stdev,{runs}", *_stats_rows(values)]) + "\n")
    header = "Run,Iteration," + ",".join(f"agent-{i}" for i in range(n))
    lines = [header] + [",".join([str(r), str(i), *map(str, result.selections[r, i])])
                        for r in range(s) for i in range(t)]
    (out / "selected-plans.csv").write_text("\n".join(lines) + "\n")
    d = result.global_response.shape[2]
    lines = ["Run,Iteration," + ",".join(f"dim-{k}" for k in range(d))]
    if goal is not None:
        lines.append("-1,-1," + ",".join(map(java_double, goal)))
    lines += [",".join([str(r), str(i), *map(java_double, result.global_response[r, i])])
              for r in range(s) for i in range(t)]
    (out / "global-response.csv").write_text("\n".join(lines) + "\n")
    lines = ["Run,Terminal Iteration"] + [f"{r},{result.termination[r]}" for r in range(s)]
    (out / "termination.csv").write_text("\n".join(lines) + "\n")
    return out

