"""The Java EPOS file formats: plan files, goal files, ``epos.properties`` and the output CSVs.

- Plan file ``agent_<i>.plans``: one plan per line, ``score:v1,v2,...,vd`` (plan index = 0-based
  line number).
- Goal (target) file: one comma-separated line of d values.
- ``epos.properties``: ``key=value`` lines (``#`` comments, optional quotes and spaces).
- Layout, as the Java tool's: it runs in a folder holding ``conf/epos.properties`` and
  ``datasets/<dataset>/`` and resolves relative paths (the dataset folder, ``shuffleFile``)
  against the working directory. That lookup wins; only a path absent there is looked for
  beside the configuration (and beside its ``conf/`` folder's parent; for the dataset also
  ``dataset/`` and ``<dataset>/`` beside it), where the Java tool would find nothing.
- Shuffle file (key ``shuffleFile``): one agent index per line, no header (``3`` or ``3,``);
  line ``p`` (0-based) names the agent whose plans vertex ``p`` carries.
- Outputs, as the Java tool writes them into ``output/<dataset>_<unix-seconds>/``:
  ``global-cost.csv``, ``local-cost.csv``, ``unfairness.csv``, ``global-complex-cost.csv``
  (``Iteration,Mean,Stdev,Run-0..``), ``selected-plans.csv`` (``Run,Iteration,agent-0..``),
  ``global-response.csv`` (``Run,Iteration,dim-0..``, first row ``-1,-1,<goal>`` when there is a
  goal), ``termination.csv`` (``Run,Terminal Iteration``), ``agents-position.csv``
  (``Run,agent-0..``: the agent of each vertex per run, numbered from 1) and
  ``indexes-histogram.csv`` (``Plan ID,Plan Scores,Run-0..``: how many agents end on each plan).
"""

from __future__ import annotations

import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .costs import GLOBAL_COSTS, SCALINGS
from .epos import EposResult, solve

__all__ = ["EposFileError", "read_plans", "write_plans", "read_goal", "write_goal", "EposConfig",
           "read_config", "write_outputs", "run_config", "output_dir", "java_double"]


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
    """The settings of an ``epos.properties`` file that I-EPOS uses, with the Java defaults.

    ``shuffle``: passes of ``Collections.shuffle`` over the initial mapping. ``mapping``: the
    ``shuffleFile``'s vertex-to-agent mapping (None: the identity). ``position_keys``: how many
    vertices the Java tool's mapping holds (``numAgents`` before it is reduced to the files
    found); its ``agents-position.csv`` lists ``0 .. position_keys - 1`` as the first run.
    """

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
    shuffle: int = 0
    mapping: np.ndarray | None = None
    position_keys: int = 0


_LOCAL_NAMES = {"INDEX": "INDEX", "DISC": "DISC", "COST": "DISC", "PREF": "PREF"}


_COUNTS = {"numAgents": 100, "numPlans": 16, "planDim": None, "numIterations": 20,
           "numSimulations": 1, "numChildren": 2}
"""Counts an ``epos.properties`` may set (each an integer >= 1), with the Java defaults (None:
taken from the dataset). ``numAgents`` and ``numPlans`` beyond what the dataset holds are reduced
to it, as the Java tool does."""

_COUNT_LIMITS = {"numAgents": 10_000_000, "numPlans": 100_000, "planDim": 10_000_000, "numIterations": 100_000,
                 "numSimulations": 10_000, "numChildren": 1_000}
"""Largest value of each count: beyond these a run could not finish (or allocate its logs)."""
MAX_SHUFFLE = 10_000
"""Largest ``shuffle``: each pass is one permutation of every agent."""
MAX_LOGGED = 10_000_000
"""Largest ``numSimulations * numIterations``: the cost logs hold one number per iteration."""


def _candidates(relative: str | Path, conf_dir: Path) -> list[Path]:
    """Where a path named in an ``epos.properties`` may be, first where the Java tool looks."""
    roots = [Path.cwd(), conf_dir] + ([conf_dir.parent] if conf_dir.name == "conf" else [])
    out: list[Path] = []
    for root in roots:
        candidate = (root / relative).absolute()
        if candidate not in out:
            out.append(candidate)
    return out


def _read_mapping(path: Path, num_agents: int, origin: str) -> np.ndarray:
    """A shuffle file: line ``p`` holds the agent carried by vertex ``p``, a permutation of
    ``0 .. num_agents - 1``. ``origin`` names the setting for the messages."""
    lines = _read_text(path).splitlines()
    while lines and not lines[-1].strip():  # trailing blank lines end the file
        lines.pop()
    if not lines:
        raise EposFileError(f"{path}: no agent index in the file ({origin})")
    mapping: list[int] = []
    seen: dict[int, int] = {}
    for lineno, line in enumerate(lines, start=1):
        text = line.replace(",", " ").strip()
        if not re.fullmatch(r"[+-]?[0-9]+", text):
            raise EposFileError(f"{path}:{lineno}: {text!r} is not an agent index, an integer per "
                                f"line ({origin})")
        if lineno > num_agents:
            raise EposFileError(f"{path}:{lineno}: more than the {num_agents} agent indices, one per "
                                f"agent ({origin})")
        agent = int(text)
        if not 0 <= agent < num_agents:
            raise EposFileError(f"{path}:{lineno}: agent index {agent} is out of range 0..{num_agents - 1} "
                                f"for {num_agents} agents ({origin})")
        if agent in seen:
            raise EposFileError(f"{path}:{lineno}: agent index {agent} is given twice (also on line "
                                f"{seen[agent]}) ({origin})")
        seen[agent] = lineno
        mapping.append(agent)
    if len(mapping) != num_agents:
        raise EposFileError(f"{path}:{len(lines)}: the file ends after {len(mapping)} agent indices, "
                            f"expected {num_agents}, one per agent ({origin})")
    return np.asarray(mapping, dtype=np.int64)


def read_config(path: str | os.PathLike) -> EposConfig:
    """Parse an ``epos.properties`` and locate its dataset, goal and shuffle files.

    The dataset folder is ``datasets/<dataset>/`` in the working directory, as for the Java tool;
    only when that is absent is it looked for beside the configuration (see the module docstring).

    Raises:
        EposFileError: naming the file, the line and the setting, e.g. a count that is not an
            integer >= 1, weights outside ``0 <= alpha, beta, alpha + beta <= 1``, an unknown cost
            or scaling, a dataset folder that is not there, a ``shuffle`` that is not an integer
            >= 0 (or > 0 with ``numAgents`` above the plan files found), a ``shuffleFile`` that is
            missing or not a permutation of the agents.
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
        if int(value) > _COUNT_LIMITS[key]:
            raise EposFileError(f"{at(key)}: {key} = {value} is above the largest supported, {_COUNT_LIMITS[key]}")
        return int(value)

    counts = {key: count(key) for key in _COUNTS}
    if counts["numSimulations"] * counts["numIterations"] > MAX_LOGGED:
        raise EposFileError(f"{at('numIterations')}: numSimulations x numIterations = "
                            f"{counts['numSimulations'] * counts['numIterations']} is above {MAX_LOGGED}")
    dataset = get("dataset", "")
    base = path.parent
    candidates = _candidates(Path("datasets") / dataset, base) if dataset else []
    for extra in ([base / "dataset", base / dataset] if dataset else [base / "dataset"]):
        if extra.absolute() not in candidates:
            candidates.append(extra.absolute())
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
    requested = counts["numAgents"]
    num_agents = min(requested, n_files)
    shuffle = 0
    if "shuffle" in props:
        value = props["shuffle"][0]
        if not re.fullmatch(r"\+?[0-9]+", value):
            raise EposFileError(f"{at('shuffle')}: shuffle = {value!r} must be an integer >= 0")
        shuffle = int(value)
        if shuffle > MAX_SHUFFLE:
            raise EposFileError(f"{at('shuffle')}: shuffle = {shuffle} is above the largest supported, {MAX_SHUFFLE}")
        if shuffle > 0 and requested > n_files:
            told = (f"numAgents = {requested} ({at('numAgents')})" if "numAgents" in props
                    else f"numAgents is not set (the Java default is {requested})")
            raise EposFileError(f"{at('shuffle')}: shuffle = {shuffle} needs numAgents <= the {n_files} "
                                f"agent_<i>.plans files in {dataset_dir}, but {told}; the Java tool "
                                f"shuffles numAgents vertices before it reduces numAgents to the files")
    mapping = None
    if "shuffleFile" in props:
        setting = props["shuffleFile"][0]
        origin = f"shuffleFile at {at('shuffleFile')}"
        if not setting:
            raise EposFileError(f"{at('shuffleFile')}: shuffleFile is empty; name a file of agent indices")
        places = _candidates(setting, base)
        found = next((c for c in places if c.is_file()), None)
        if found is None:
            raise EposFileError(f"{at('shuffleFile')}: shuffleFile {setting!r} not found (looked in "
                                f"{', '.join(str(c) for c in places)})")
        mapping = _read_mapping(found, num_agents, origin)
    # The Java mapping holds numAgents vertices before the count is reduced, unless it is read
    # from a file and not shuffled.
    position_keys = num_agents if mapping is not None and "shuffle" not in props else requested
    return EposConfig(
        dataset_dir=dataset_dir, dataset=dataset, num_agents=num_agents,
        num_plans=counts["numPlans"] or 0, plan_dim=counts["planDim"] or 0,
        num_iterations=counts["numIterations"], num_simulations=counts["numSimulations"],
        num_children=counts["numChildren"], alpha=alpha, beta=beta,
        global_cost=names["globalCostFunction"], local_cost=_LOCAL_NAMES[names["localCostFunction"]],
        scaling=names["scaling"], goal_path=goal_path, shuffle=shuffle, mapping=mapping,
        position_keys=position_keys,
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


def output_dir(cfg: EposConfig) -> Path:
    """The Java tool's output folder: ``output/<dataset>_<unix-seconds>/`` in the working
    directory (the dataset folder's name when the configuration names no dataset)."""
    return Path.cwd() / "output" / f"{cfg.dataset or cfg.dataset_dir.name}_{int(time.time())}"


def run_config(path: str | os.PathLike, out_dir: str | os.PathLike | None = None,
               java_compat: bool = True, seed: int = 0) -> tuple[EposResult, Path]:
    """What ``mset epos CONF`` does: read the config and dataset, solve, write the outputs into
    ``out_dir`` (default: :func:`output_dir`). ``seed`` seeds the default mode's NumPy RNG."""
    cfg = read_config(path)
    plans, scores, goal = load_dataset(cfg)
    result = solve(plans, goal, iterations=cfg.num_iterations, children=cfg.num_children,
                   alpha=cfg.alpha, beta=cfg.beta, cost=cfg.global_cost, scaling=cfg.scaling,
                   simulations=cfg.num_simulations, java_compat=java_compat, scores=scores,
                   local_cost=cfg.local_cost, mapping=cfg.mapping, shuffle=cfg.shuffle, seed=seed)
    out = Path(out_dir) if out_dir is not None else output_dir(cfg)
    write_outputs(out, result, goal, scores=scores, position_keys=cfg.position_keys)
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


def write_outputs(out_dir: str | os.PathLike, result: EposResult, goal: np.ndarray | None = None,
                  scores: np.ndarray | None = None, position_keys: int | None = None) -> Path:
    """Write the Java tool's output CSVs for a result into ``out_dir``.

    ``scores`` ``(N, P)`` (by agent) are needed for ``indexes-histogram.csv``, which is written
    only with them. A ``java_compat`` result is written with the Java tool's logging quirks:
    run 0 of ``selected-plans.csv`` has a column per vertex (later runs one per agent), and run 0
    of ``agents-position.csv`` lists ``0 .. position_keys - 1`` (default N), not the mapping.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s, t, n = result.selections.shape
    runs = ",".join(f"Run-{k}" for k in range(s))
    for name, values in (("global-cost", result.global_cost), ("local-cost", result.local_cost),
                         ("unfairness", result.unfairness),
                         ("global-complex-cost", result.complex_cost)):
        (out / f"{name}.csv").write_text("\n".join([f"Iteration,Mean,Stdev,{runs}", *_stats_rows(values)]) + "\n")
    java = bool(result.config.get("java_compat"))
    selections = result.selections.copy()
    if java:  # the Java logger keys run 0 by vertex and later runs by agent
        selections[0] = result.selections[0][:, result.mappings[0]]
    header = "Run,Iteration," + ",".join(f"agent-{i}" for i in range(n))
    lines = [header] + [",".join([str(r), str(i), *map(str, selections[r, i])])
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
    lines = ["Run," + ",".join(f"agent-{i}" for i in range(n))]
    for r in range(s):
        # The Java logger prints the keys of its mapping for run 0, not the mapping.
        row = range(position_keys or n) if java and r == 0 else result.mappings[r]
        lines.append(f"{r + 1}," + "".join(f"{v}," for v in row))
    (out / "agents-position.csv").write_text("\n".join(lines) + "\n")
    if scores is not None:
        _write_histogram(out / "indexes-histogram.csv", result, np.asarray(scores, dtype=np.float64))
    return out


def _write_histogram(path: Path, result: EposResult, scores: np.ndarray) -> None:
    """``indexes-histogram.csv``: per plan index, how many agents end on it in each run, and the
    score of that plan at the lowest vertex that ends on it in run 0 (NaN if none does)."""
    final = result.selections[:, -1]  # (S, N) by agent
    vertex_agent = result.mappings[0]
    vertex_plan = final[0, vertex_agent]
    lines = ["Plan ID,Plan Scores," + ",".join(f"Run-{r}" for r in range(len(final)))]
    for plan in range(scores.shape[1]):
        vertices = np.flatnonzero(vertex_plan == plan)
        score = scores[vertex_agent[vertices[0]], plan] if len(vertices) else math.nan
        counts = [str(int(np.sum(row == plan))) for row in final]
        lines.append(",".join([str(plan), java_double(score), *counts]))
    path.write_text("\n".join(lines) + "\n")
