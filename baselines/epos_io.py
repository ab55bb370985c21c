r"""The Java EPOS file formats: plan files, goal files, ``epos.properties`` and the output CSVs.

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
  Every file written (outputs, plan and goal files) is written whole beside its name and renamed
  over it: a link or special file planted at the name is replaced, never written through.

Reading. Every input is a regular file of at most :data:`MAX_CONFIG_BYTES` (``epos.properties``)
or :data:`MAX_DATA_BYTES` (plan, goal and shuffle files), UTF-8 text; anything else is an
:class:`EposFileError` naming the file. Numbers are read as the Java tool reads each field, in
both modes (``java_compat`` changes how I-EPOS runs, not what a file means):

=====================================  ==========================================================
field                                  the Java tool's parser
=====================================  ==========================================================
``.plans`` score and values            ``Scanner.nextDouble`` (``Locale.US``) on the text between
                                       ``:`` and ``,`` (``FileVectorDataset.parsePlan``)
goal (target) values                   ``Double.parseDouble`` of each ``,``-separated field, its
                                       control and format characters (``\p{C}``) dropped first
``weightsString`` (alpha, beta)        ``Double.parseDouble`` of each ``,``-separated field, the
                                       value's spaces, tabs, line breaks and quotes dropped first
                                       (anywhere in it, as the Java tool's ``propertyCleanUp``)
``numAgents``, ``numPlans``,           ``Integer.parseInt``, the value's spaces, tabs, line
``planDim``, ``numIterations``,        breaks and quotes dropped first, then its ``\p{C}``
``numSimulations``, ``numChildren``,   characters (so ``1 6`` is 16, as in Java)
``shuffle``
shuffle file lines                     ``Integer.parseInt`` of the line, ``,`` made a space and
                                       characters up to U+0020 trimmed
=====================================  ==========================================================

- ``Double.parseDouble``: characters up to U+0020 around the number are ignored; an optional sign;
  ``NaN`` or ``Infinity`` spelled so; ASCII decimal digits with an optional fraction and exponent,
  or hexadecimal ``0x<hex digits>[.<hex digits>]p<exponent>`` (the binary exponent required);
  then an optional ``f``, ``F``, ``d`` or ``D``. Nothing else: no ``_``, no digits of other
  scripts, no ``inf`` or ``nan``. So ``0x1p3`` is 8 and ``1d`` is 1; ``1_000`` and ``١`` are
  refused.
- ``Scanner.nextDouble``: exactly the text between the delimiters (no spaces around it); an
  optional sign; decimal digits of any script (Unicode ``Nd`` in the Basic Multilingual Plane, as
  Java's ``Character.isDigit`` reads a UTF-16 unit) with an optional fraction and exponent; the
  score may group thousands with ``,`` (``1,000``); hexadecimal only with a point and a binary
  exponent (``0x1.0p3``); ``NaN``, ``Infinity``; no suffix. So ``١`` and ``１`` are 1;
  ``0x1p3``, ``1d`` and ``1_000`` are refused. Commas ending a line end its values, as in Java.
- ``Integer.parseInt``: an optional ``+`` or ``-`` and decimal digits of any script (Java's
  ``Character.digit``), nothing else, from -2147483648 to 2147483647.

A value these parsers refuse is an :class:`EposFileError` naming the file, the line and the field,
and so is a value they read as NaN or infinite (I-EPOS needs finite numbers). Where the Java tool
reads a line only in part (it stops a plan's values at the first it cannot read, keeping a shorter
plan) or fails on it (a blank line in a plan file), this reader refuses the line, or skips blank
lines; it reads ``epos.properties`` as UTF-8 where Java reads ISO-8859-1 with ``\uXXXX`` escapes
(the same for ASCII files, which the shipped configurations are).
"""

from __future__ import annotations

import math
import os
import re
import time
import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import atomic_output, make_folder, read_bounded, shown
from .costs import GLOBAL_COSTS, SCALINGS
from .epos import EposResult, solve

__all__ = ["EposFileError", "MAX_CONFIG_BYTES", "MAX_DATA_BYTES", "read_plans", "write_plans", "read_goal",
           "write_goal", "EposConfig", "read_config", "write_outputs", "run_config", "output_dir", "java_double", "parse_java_double",
           "scan_java_double", "parse_java_int"]

MAX_CONFIG_BYTES = 2**20
"""Largest ``epos.properties`` read, in bytes (the Java tool's own are about 5 KB)."""
MAX_DATA_BYTES = 256 * 2**20
"""Largest plan, goal or shuffle file read, in bytes: 16 plans of 800,000 values each, written as
``Double.toString`` writes them (about 20 bytes a value)."""


class EposFileError(ValueError):
    """An EPOS input could not be read; the message names the file, line and problem."""


def _read_text(path: Path, max_bytes: int) -> str:
    """The text of the regular file ``path`` of at most ``max_bytes``; a missing, unreadable,
    special, oversized or non-UTF-8 file is an :class:`EposFileError` naming the file (and the
    line of the first bad byte)."""
    try:
        data = read_bounded(path, max_bytes)
    except OSError as exc:
        raise EposFileError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        lineno = data.count(b"\n", 0, exc.start) + 1
        raise EposFileError(f"{path}:{lineno}: not UTF-8 text (byte 0x{data[exc.start]:02x}); "
                            f"is it a binary file?") from None


# ----------------------------------------------------------------------------- numbers, as Java reads them

_LINE_ENDS = re.compile(r"\r\n|\r|\n")  # BufferedReader.readLine's, which Files.lines and Properties.load use
_SCANNER_LINE_ENDS = re.compile("\r\n|[\n\r\u2028\u2029\u0085]")  # Scanner.nextLine's
_JAVA_TRIM = "".join(map(chr, range(0x21)))  # String.trim drops every character up to U+0020
_CLEANUP = str.maketrans("", "", " \t\n\x0b\f\r\"'")  # the Java tool's propertyCleanUp: \s and quotes
_ASCII_DECIMAL = r"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_PARSE_DOUBLE = re.compile(rf"[+-]?(?:NaN|Infinity|(?:{_ASCII_DECIMAL}|0[xX](?:[0-9a-fA-F]+(?:\.[0-9a-fA-F]*)?"
                           rf"|\.[0-9a-fA-F]+)[pP][+-]?[0-9]+)[fFdD]?)")
# Scanner's float pattern for Locale.US; \d is any Unicode decimal digit, as Java's \p{javaDigit}.
_SCANNER_HEX = r"0[xX][0-9a-fA-F]*\.[0-9a-fA-F]+[pP][+-]?[0-9]+"  # Double.parseDouble then needs the exponent
_SCANNER_VALUE = re.compile(rf"[+-]?(?:NaN|Infinity|{_SCANNER_HEX}|(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)")
_SCANNER_SCORE = re.compile(rf"[+-]?(?:NaN|Infinity|{_SCANNER_HEX}"
                            rf"|(?:(?:[^\D0]\d?\d?(?:,\d\d\d)+|\d+)(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)")
_PARSE_INT = re.compile(r"[+-]?\d+")
# Lines and fields of plain ASCII decimals, which every parser above reads as Python's float does.
_PLAIN_PLAN = re.compile(rf"[+-]?{_ASCII_DECIMAL}:[+-]?{_ASCII_DECIMAL}(?:,[+-]?{_ASCII_DECIMAL})*,*")
_PLAIN_VALUES = re.compile(rf"[+-]?{_ASCII_DECIMAL}(?:,[+-]?{_ASCII_DECIMAL})*")

_DOUBLE_RULE = ("Double.parseDouble, which takes ASCII decimal digits with an optional fraction, exponent and "
                "f/F/d/D suffix, hexadecimal 0x<digits>p<exponent>, NaN or Infinity")
_SCANNER_RULE = ("Scanner.nextDouble, which takes decimal digits with an optional fraction and exponent, "
                 "hexadecimal 0x<digits>.<digits>p<exponent>, NaN or Infinity, without spaces or a suffix")
_INT_RULE = "Integer.parseInt, which takes an optional sign and decimal digits, from -2147483648 to 2147483647"


def _lines(text: str, ends: re.Pattern = _LINE_ENDS) -> list[str]:
    """The lines of ``text`` split at ``ends`` (a final line end ends the last line)."""
    lines = ends.split(text)
    if lines[-1] == "":
        lines.pop()
    return lines


def _java_split(text: str, sep: str = ",") -> list[str]:
    """``String.split``: the fields between ``sep``, empty fields at the end dropped."""
    if sep not in text:
        return [text]
    fields = text.split(sep)
    while fields and fields[-1] == "":
        fields.pop()
    return fields


def _without_controls(text: str) -> str:
    """The Java tool's ``clearNumericString``: ``text`` without its ``\\p{C}`` characters (control,
    format, private-use, surrogate and unassigned code points)."""
    return text if text.isascii() and text.isprintable() else "".join(
        c for c in text if unicodedata.category(c)[0] != "C")


def _double(token: str) -> float:
    """The double of a token one of the float patterns accepted: digits of other scripts become
    ASCII, thousands commas and a f/F/d/D suffix go, hexadecimal beyond the doubles is infinite
    (as in Java)."""
    if not token.isascii():
        token = "".join(str(unicodedata.decimal(c)) if c.isdecimal() else c for c in token)
    if "x" in token or "X" in token:
        body = token.rstrip("fFdD")
        try:
            return float.fromhex(body)
        except OverflowError:
            return -math.inf if body.startswith("-") else math.inf
    return float(token.replace(",", "").rstrip("fFdD"))


def _in_bmp(token: str) -> bool:
    """Whether every character of ``token`` is one UTF-16 unit (Java reads digits unit by unit)."""
    return token.isascii() or all(ord(c) <= 0xFFFF for c in token)


def parse_java_double(text: str) -> float | None:
    """Java's ``Double.parseDouble(text)`` (see the module docstring), or None where it throws."""
    token = text.strip(_JAVA_TRIM)
    return _double(token) if _PARSE_DOUBLE.fullmatch(token) else None


def scan_java_double(token: str, score: bool = False) -> float | None:
    """What Java's ``Scanner.nextDouble`` (``Locale.US``) reads from the token ``token`` (a plan's
    ``score`` may group thousands), or None where it reads no double."""
    pattern = _SCANNER_SCORE if score else _SCANNER_VALUE
    return _double(token) if pattern.fullmatch(token) and _in_bmp(token) else None


def parse_java_int(text: str) -> int | None:
    """Java's ``Integer.parseInt(text)`` (see the module docstring), or None where it throws."""
    if not (_PARSE_INT.fullmatch(text) and _in_bmp(text)):
        return None
    sign, digits = (-1, text[1:]) if text[0] == "-" else (1, text.lstrip("+"))
    digits = "".join(str(unicodedata.decimal(c)) for c in digits).lstrip("0") or "0"
    value = sign * int(digits) if len(digits) <= 10 else None
    return value if value is not None and -2**31 <= value < 2**31 else None


def _finite(value: float, token: str, where: str, field: str) -> float:
    if not math.isfinite(value):
        raise EposFileError(f"{where}: {field} {shown(token)} is not finite (the Java tool reads it as "
                            f"{java_double(value)}); I-EPOS needs finite numbers")
    return value


def _plan_line(line: str, where: str) -> tuple[float, list[float]]:
    """The score and values of one plan line ``score:v1,v2,...`` (``where`` names the line)."""
    score_text, sep, values_text = line.partition(":")
    if not sep:
        raise EposFileError(f"{where}: expected 'score:v1,v2,...'")
    if _PLAIN_PLAN.fullmatch(line):
        score, values = float(score_text), [float(v) for v in values_text.rstrip(",").split(",")]
        if math.isfinite(score) and all(map(math.isfinite, values)):
            return score, values
    fields = _java_split(values_text)
    if fields in ([], [""]):
        raise EposFileError(f"{where}: no values after the score (expected 'score:v1,v2,...')")
    parsed = []
    for field, token, score in [("the score", score_text, True)] + [(f"value {k}", t, False)
                                                                     for k, t in enumerate(fields, start=1)]:
        value = scan_java_double(token, score)
        if value is None:
            raise EposFileError(f"{where}: {field} {shown(token)} is not a number as the Java tool reads plans "
                                f"({_SCANNER_RULE})")
        parsed.append(_finite(value, token, where, field))
    return parsed[0], parsed[1:]


def read_plans(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """One agent's plans: ``(vectors (P, d), scores (P,))``. Blank lines are skipped; a line
    that is not ``score:v1,v2,...`` of numbers as the Java tool reads them (see the module
    docstring), or has another number of values than the first plan, is an
    :class:`EposFileError` naming the file, the line and the field."""
    path = Path(path)
    vectors, scores = [], []
    for lineno, line in enumerate(_lines(_read_text(path, MAX_DATA_BYTES), _SCANNER_LINE_ENDS), start=1):
        if not line.strip():
            continue
        score, values = _plan_line(line, f"{path}:{lineno}")
        if vectors and len(values) != len(vectors[0]):
            raise EposFileError(f"{path}:{lineno}: {len(values)} values, expected {len(vectors[0])}")
        vectors.append(values)
        scores.append(score)
    if not vectors:
        raise EposFileError(f"{path}: no plan in the file")
    return np.asarray(vectors), np.asarray(scores)


def _write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` whole beside ``path`` and rename it over ``path`` (:func:`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_plans(path: str | os.PathLike, vectors: np.ndarray, scores: np.ndarray | None = None) -> None:
    """Write one agent's plans (scores default to 0)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    scores = np.zeros(len(vectors)) if scores is None else np.asarray(scores, dtype=np.float64)
    lines = [f"{java_double(s)}:" + ",".join(java_double(v) for v in vec) for s, vec in zip(scores, vectors)]
    _write_text(path, "\n".join(lines) + "\n")


def read_goal(path: str | os.PathLike) -> np.ndarray:
    """The goal (target) signal: the first non-empty line's comma-separated values, ``(d,)``, each
    read as the Java tool reads it (see the module docstring)."""
    path = Path(path)
    lines = _lines(_read_text(path, MAX_DATA_BYTES))
    lineno = next((i for i, line in enumerate(lines, start=1) if line.strip()), None)
    if lineno is None:
        raise EposFileError(f"{path}: the goal file is empty")
    line, where = lines[lineno - 1], f"{path}:{lineno}"
    if _PLAIN_VALUES.fullmatch(line):
        goal = np.asarray([float(v) for v in line.split(",")])
        if np.all(np.isfinite(goal)):
            return goal
    fields = _java_split(line)
    if not fields:
        raise EposFileError(f"{where}: no value on the line")
    goal = []
    for k, field in enumerate(fields, start=1):
        value = parse_java_double(_without_controls(field))
        if value is None:
            raise EposFileError(f"{where}: value {k} {shown(field.strip(_JAVA_TRIM))} is not a number as the Java tool reads "
                                f"goals ({_DOUBLE_RULE})")
        goal.append(_finite(value, field.strip(), where, f"value {k}"))
    return np.asarray(goal)


def write_goal(path: str | os.PathLike, goal: np.ndarray) -> None:
    """Write a goal (target) file: one line of comma-separated values."""
    _write_text(path, ",".join(java_double(v) for v in np.asarray(goal, dtype=np.float64)) + "\n")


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
    lines = _lines(_read_text(path, MAX_DATA_BYTES))
    while lines and not lines[-1].strip():  # trailing blank lines end the file
        lines.pop()
    if not lines:
        raise EposFileError(f"{path}: no agent index in the file ({origin})")
    mapping: list[int] = []
    seen: dict[int, int] = {}
    for lineno, line in enumerate(lines, start=1):
        text = line.replace(",", " ").strip(_JAVA_TRIM)
        agent = parse_java_int(text)
        if agent is None:
            raise EposFileError(f"{path}:{lineno}: {shown(text)} is not an agent index, an integer per line "
                                f"as the Java tool reads them ({_INT_RULE}) ({origin})")
        if lineno > num_agents:
            raise EposFileError(f"{path}:{lineno}: more than the {num_agents} agent indices, one per "
                                f"agent ({origin})")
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
    props: dict[str, tuple[str, str, int]] = {}  # key: (value as a name, value as given, line)
    for lineno, line in enumerate(_lines(_read_text(path, MAX_CONFIG_BYTES)), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key, sep, value = stripped.partition("=")
        if not sep:
            continue
        # Shown in messages as trimmed as Java trims (a no-break space stays visible as \xa0).
        props[key.strip()] = (value.strip(_JAVA_TRIM).strip('"').strip(_JAVA_TRIM), value, lineno)

    def at(key: str) -> str:
        return f"{path}:{props[key][2]}" if key in props else str(path)

    def get(key: str, default: str) -> str:
        return props[key][0] if key in props else default

    def integer(key: str, low: int) -> int:
        """The integer setting ``key`` (present), as the Java tool reads it, at least ``low``."""
        shown_value, given, _ = props[key]
        value = parse_java_int(_without_controls(given.translate(_CLEANUP)))
        if value is None:
            raise EposFileError(f"{at(key)}: {key} = {shown(shown_value)} must be an integer >= {low}, as the "
                                f"Java tool reads it ({_INT_RULE})")
        if value < low:
            raise EposFileError(f"{at(key)}: {key} = {shown(shown_value)} must be an integer >= {low}")
        return value

    def count(key: str) -> int | None:
        if key not in props:
            return _COUNTS[key]
        value = integer(key, 1)
        if value > _COUNT_LIMITS[key]:
            raise EposFileError(f"{at(key)}: {key} = {value} is above the largest supported, {_COUNT_LIMITS[key]}")
        return value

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
    # The first place that holds anything wins (as the working directory wins for the Java tool):
    # something else of that name there is refused, never passed over for another place's copy.
    dataset_dir = next((c for c in candidates if os.path.lexists(c)), None)
    if dataset_dir is None:
        raise EposFileError(f"{at('dataset')}: dataset folder not found (looked in "
                            f"{', '.join(str(c) for c in candidates)})")
    if not dataset_dir.is_dir():
        raise EposFileError(f"{at('dataset')}: {dataset_dir} is not a folder (the dataset folder is looked for "
                            "there first)")
    weights = get("weightsString", "0.0,0.0")
    fields = _java_split(props["weightsString"][1].translate(_CLEANUP)) if "weightsString" in props else ["0", "0"]
    if len(fields) != 2:
        raise EposFileError(f"{at('weightsString')}: weightsString {shown(weights)} must be 'alpha,beta'")
    alpha, beta = (parse_java_double(w) for w in fields)
    for name, value, text in (("alpha", alpha, fields[0]), ("beta", beta, fields[1])):
        if value is None:
            raise EposFileError(f"{at('weightsString')}: weightsString {shown(weights)}: {name} {shown(text)} is not a "
                                f"number as the Java tool reads it ({_DOUBLE_RULE})")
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
        shuffle = integer("shuffle", 0)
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
        found = next((c for c in places if os.path.lexists(c)), None)  # the first place wins, as above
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
    if out_dir is None:
        out = output_dir(cfg)
        make_folder(out.parent)  # the Java tool's output/ folder, never a link planted in the working directory
    else:
        out = Path(out_dir)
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
    """Write the Java tool's output CSVs for a result into ``out_dir`` (created if absent; each
    file written whole and renamed over its name, see the module docstring).

    ``scores`` ``(N, P)`` (by agent) are needed for ``indexes-histogram.csv``, which is written
    only with them. A ``java_compat`` result is written with the Java tool's logging quirks:
    run 0 of ``selected-plans.csv`` has a column per vertex (later runs one per agent), and run 0
    of ``agents-position.csv`` lists ``0 .. position_keys - 1`` (default N), not the mapping.
    """
    out = make_folder(out_dir)
    s, t, n = result.selections.shape
    runs = ",".join(f"Run-{k}" for k in range(s))
    for name, values in (("global-cost", result.global_cost), ("local-cost", result.local_cost),
                         ("unfairness", result.unfairness),
                         ("global-complex-cost", result.complex_cost)):
        _write_text(out / f"{name}.csv", "\n".join([f"Iteration,Mean,Stdev,{runs}", *_stats_rows(values)]) + "\n")
    java = bool(result.config.get("java_compat"))
    selections = result.selections.copy()
    if java:  # the Java logger keys run 0 by vertex and later runs by agent
        selections[0] = result.selections[0][:, result.mappings[0]]
    header = "Run,Iteration," + ",".join(f"agent-{i}" for i in range(n))
    lines = [header] + [",".join([str(r), str(i), *map(str, selections[r, i])])
                        for r in range(s) for i in range(t)]
    _write_text(out / "selected-plans.csv", "\n".join(lines) + "\n")
    d = result.global_response.shape[2]
    lines = ["Run,Iteration," + ",".join(f"dim-{k}" for k in range(d))]
    if goal is not None:
        lines.append("-1,-1," + ",".join(map(java_double, goal)))
    lines += [",".join([str(r), str(i), *map(java_double, result.global_response[r, i])])
              for r in range(s) for i in range(t)]
    _write_text(out / "global-response.csv", "\n".join(lines) + "\n")
    lines = ["Run,Terminal Iteration"] + [f"{r},{result.termination[r]}" for r in range(s)]
    _write_text(out / "termination.csv", "\n".join(lines) + "\n")
    lines = ["Run," + ",".join(f"agent-{i}" for i in range(n))]
    for r in range(s):
        # The Java logger prints the keys of its mapping for run 0, not the mapping.
        row = range(position_keys or n) if java and r == 0 else result.mappings[r]
        lines.append(f"{r + 1}," + "".join(f"{v}," for v in row))
    _write_text(out / "agents-position.csv", "\n".join(lines) + "\n")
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
    _write_text(path, "\n".join(lines) + "\n")
