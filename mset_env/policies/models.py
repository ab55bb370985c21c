"""Weights-only policy models: loading one reads numbers, never runs code from the file.

A model is two files with one stem, written by ``mset train sb3`` (and by ``mset export-model``
from a trusted SB3 or RLlib file):

- ``model.npz``: the policy network's arrays, an archive of ``.npy`` files as ``numpy.savez`` writes
  them, read without unpickling anything, as ``numpy.load(..., allow_pickle=False)`` reads (so an
  array of Python objects, the only way an ``.npz`` can carry a pickle, is refused);
- ``model.json``: what the arrays mean and where the model may fly::

    {"format": "mset-env-policy", "version": 1, "framework": "stable-baselines3", "algorithm": "PPO",
     "observation_space": {"type": "Box", "shape": [47], "low": [...], "high": [...], "dtype": "float32"},
     "action_space": {"type": "Discrete", "n": 8, "start": 0},
     "network": {"layers": [{"weight": "policy.0.weight", "bias": "policy.0.bias", "activation": "tanh"},
                            ..., {"weight": "action.weight", "bias": "action.bias", "activation": null}]},
     "env": {"mission": "testbed", "action_mode": "waypoint", "action_repeat": 10, ...},
     "training": {...}}

The network is a multilayer perceptron: each layer computes ``activation(x @ weight.T + bias)``
(``tanh``, ``relu`` or none), in float32 as the frameworks do. Its output is the action
distribution's parameters; :meth:`PolicyNetwork.act` takes the greedy action of it, as
stable-baselines3's ``predict(..., deterministic=True)`` does: the arg-max of the logits of a
``Discrete`` space (plus its ``start``), or the mean of a ``Box`` space's Gaussian clipped to the
space's bounds. Arrays in the ``.npz`` that no layer names (a value network, say) are kept but
not used. Flying a model needs NumPy alone, no deep-learning framework.

Everything in both files is checked on loading: known keys and types (each key once), finite
numbers, array shapes that chain from the observation size to the action space. Sizes are bounded
before anything large is read, so a hostile file cannot exhaust memory: both are regular files
(never a pipe or a device), ``model.json`` of at most :data:`MAX_JSON_BYTES` and ``model.npz`` of
at most :data:`MAX_NPZ_BYTES`; the archive's member list, each member's declared size and each ``.npy``
header (numeric dtype and shape) are checked before any array data is decompressed, and the
arrays hold at most :data:`MAX_ELEMENTS` numbers in all. Errors name the file and the entry
(:class:`ModelError`, the only exception a bad file raises).
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .policy import Policy, check_trained_model, flight_settings
from ..sim.checks import is_json_number
from ..files import atomic_output, load_json, read_bounded, shown

__all__ = ["FORMAT", "VERSION", "ModelError", "PolicyNetwork", "model_paths", "is_model", "load_model",
           "save_model", "space_to_json", "torch_mlp_layers", "check_same_actions", "WeightsPolicy", "load_weights_policy",
           "ppo_testbed", "ppo_testbed_safe", "ppo_swarm", "shipped_model", "SHIPPED"]

FORMAT = "mset-env-policy"
VERSION = 1
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0, dtype=np.float32), None: lambda x: x}
MAX_ARRAYS = 256  # more arrays than any perceptron of the package needs: the file is refused
MAX_ELEMENTS = 50_000_000  # numbers in all the arrays together (200 MB of float32 weights)
MAX_BYTES = 8 * MAX_ELEMENTS  # the arrays' data as stored, in all (float64 at most, in effect)
MAX_SPACE_SIZE = 1_000_000  # observation size and number of discrete actions
MAX_JSON_BYTES = 64 * 2**20  # model.json; an observation space of MAX_SPACE_SIZE bounds fits
_MAX_NPY_HEADER = 10_000  # numpy's own limit on an .npy header
MAX_NPZ_BYTES = MAX_BYTES + MAX_BYTES // 64 + MAX_ARRAYS * 16 * 1024  # the data, deflate's growth, the headers
_MAX_DIRECTORY_BYTES = MAX_ARRAYS * 1024  # the zip's list of members, read whole by zipfile
_EOCD = struct.Struct("<4s4H2LH")  # a zip's end-of-central-directory record

_KEYS = {"format", "version", "framework", "algorithm", "observation_space", "action_space", "network", "env",
         "training"}
_REQUIRED = {"format", "version", "observation_space", "action_space", "network"}


class ModelError(ValueError):
    """A model file that cannot be read as a weights-only policy; the message names the file."""


# ---------------------------------------------------------------------------------------- paths

def model_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(model.npz, model.json)`` of a model given as either file, their stem, or a folder that
    holds ``model.npz``."""
    p = Path(path)
    if p.is_dir():
        p = p / "model.npz"
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


def is_model(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a weights-only model (both files exist); reads nothing."""
    npz, meta = model_paths(path)
    return npz.is_file() and meta.is_file()


# ---------------------------------------------------------------------------------------- spaces

def space_to_json(space) -> dict:
    """A Gymnasium ``Box`` or ``Discrete`` space as the JSON of ``model.json``."""
    name = type(space).__name__
    if name == "Discrete":
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if name == "Box":
        return {"type": "Box", "shape": list(space.shape), "low": np.asarray(space.low, np.float64).ravel().tolist(),
                "high": np.asarray(space.high, np.float64).ravel().tolist(), "dtype": str(np.dtype(space.dtype))}
    raise ModelError(f"a model's spaces must be Box or Discrete, got {space}")


def _space_from_json(data: Any, label: str):
    import gymnasium.spaces as spaces

    if not isinstance(data, dict):
        raise ModelError(f"{label} must be an object, got {type(data).__name__}")
    kind = data.get("type")
    if kind == "Discrete":
        _only(data, {"type", "n", "start"}, label)
        n = _integer(data.get("n"), f"{label}.n", 1, MAX_SPACE_SIZE)
        start = _integer(data.get("start", 0), f"{label}.start", -2**31, 2**31 - 1)
        return spaces.Discrete(n, start=start)
    if kind == "Box":
        _only(data, {"type", "shape", "low", "high", "dtype"}, label)
        shape = data.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1):
            raise ModelError(f"{label}.shape must be a list of one integer, got {shown(shape)}")
        size = _integer(shape[0], f"{label}.shape[0]", 1, MAX_SPACE_SIZE)
        if data.get("dtype", "float32") != "float32":
            raise ModelError(f"{label}.dtype must be 'float32', got {shown(data.get('dtype'))}")
        low = _numbers(data.get("low"), size, f"{label}.low")
        high = _numbers(data.get("high"), size, f"{label}.high")
        if not (low <= high).all():
            raise ModelError(f"{label}: low must not exceed high")
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    raise ModelError(f"{label}.type must be 'Box' or 'Discrete', got {shown(kind)}")


def _only(data: dict, keys: set, label: str) -> None:
    unknown = sorted(set(data) - keys)
    if unknown:
        raise ModelError(f"{label}: unknown key {unknown[0]!r} (known: {', '.join(sorted(keys))})")


def _integer(value: Any, label: str, minimum: int, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        raise ModelError(f"{label} must be an integer in {minimum}..{maximum}, got {shown(value)}")
    return value


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _numbers(values: Any, size: int, label: str) -> np.ndarray:
    """``size`` float32 numbers or infinities (a space's bounds)."""
    if not isinstance(values, list) or len(values) != size:
        raise ModelError(f"{label} must be a list of {size} numbers")
    if not all(is_json_number(v) for v in values):
        raise ModelError(f"{label} must hold numbers only")
    # Compared as Python numbers: an integer of any size, never converted to a float that overflows.
    big = next((v for v in values if abs(v) > _FLOAT32_MAX and not (isinstance(v, float) and math.isinf(v))), None)
    if big is not None:
        raise ModelError(f"{label}: {shown(big)} is beyond the float32 range (use Infinity for no bound)")
    arr = np.asarray(values, np.float64)
    if np.isnan(arr).any():
        raise ModelError(f"{label} must be numbers or infinities, not NaN")
    return arr


# ---------------------------------------------------------------------------------------- the network

class PolicyNetwork:
    """A loaded weights-only model: its spaces, its env settings and the greedy action map."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray, str | None]], observation_space, action_space,
                 meta: dict, path: Path) -> None:
        self.layers = layers
        self.observation_space = observation_space
        self.action_space = action_space
        self.meta = meta
        self.path = path
        self.env = dict(meta.get("env") or {})
        self._discrete = hasattr(action_space, "n")

    def outputs(self, observations: np.ndarray) -> np.ndarray:
        """``(K, out)`` float32 distribution parameters for ``(K, D)`` observations."""
        x = np.asarray(observations, np.float32)
        for weight, bias, activation in self.layers:
            x = ACTIVATIONS[activation](x @ weight.T + bias)
        return x

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Greedy actions: ``(K,)`` int64 for a Discrete space, ``(K, dim)`` float32 for a Box."""
        out = self.outputs(observations)
        if self._discrete:
            return np.argmax(out, axis=1) + int(self.action_space.start)
        return np.clip(out, self.action_space.low, self.action_space.high).astype(np.float32)


def load_model(path: str | os.PathLike) -> PolicyNetwork:
    """Read a weights-only model (see the module docstring); raises :class:`ModelError`."""
    npz_path, json_path = model_paths(path)
    for p in (npz_path, json_path):
        if not p.exists():  # other kinds of file are refused when read
            raise ModelError(f"{p}: no such model file (a model is model.npz plus model.json)")
    meta = _read_json(json_path)
    label = str(json_path)
    if not isinstance(meta, dict):
        raise ModelError(f"{label}: the description must be a JSON object")
    _only(meta, _KEYS, label)
    missing = sorted(_REQUIRED - set(meta))
    if missing:
        raise ModelError(f"{label}: missing key {missing[0]!r}")
    if meta["format"] != FORMAT:
        raise ModelError(f"{label}: format is {shown(meta['format'])}, expected {FORMAT!r}")
    version = meta["version"]
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        raise ModelError(f"{label}: version {shown(version)} is not one this installation reads (the integer "
                         f"{VERSION})")
    for key in ("env", "training"):
        if not isinstance(meta.get(key, {}), dict):
            raise ModelError(f"{label}: {key} must be an object")
    obs_space = _space_from_json(meta["observation_space"], f"{label}: observation_space")
    act_space = _space_from_json(meta["action_space"], f"{label}: action_space")
    arrays = _read_arrays(npz_path)
    layers = _layers(meta["network"], arrays, obs_space, act_space, label, str(npz_path))
    return PolicyNetwork(layers, obs_space, act_space, meta, npz_path)


def _read_json(path: Path) -> Any:
    """``model.json`` parsed: at most :data:`MAX_JSON_BYTES`, UTF-8, each key of an object once."""
    return load_json(path, MAX_JSON_BYTES, "the model description", ModelError)


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` (a regular file of at most :data:`MAX_NPZ_BYTES`), each checked
    from the archive's directory and its ``.npy`` header before its data is decompressed."""
    try:
        data = read_bounded(path, MAX_NPZ_BYTES)
    except OSError as exc:
        raise ModelError(f"{path}: cannot read the model's arrays ({exc.strerror or exc})") from None
    try:
        handle = io.BytesIO(data)
        _check_directory(handle, path)
        with zipfile.ZipFile(handle) as archive:
            return _read_members(archive, path)
    except ModelError:
        raise
    # What zipfile, zlib and numpy's header reader raise for a damaged or crafted file.
    except (OSError, EOFError, ValueError, KeyError, RuntimeError, NotImplementedError, struct.error, zlib.error,
            zipfile.BadZipFile) as exc:
        raise ModelError(f"{path}: not a readable .npz archive ({exc})") from None


def _check_directory(handle, path: Path) -> None:
    """Refuse an archive whose member list (which ``zipfile`` reads whole, as long as the archive's
    end record says) is larger than a model's can be, before ``zipfile`` reads it. A model never
    needs a zip64 end record (numpy writes one only past 65,535 members or 4 GB), so one is refused."""
    size = handle.seek(0, os.SEEK_END)
    tail_len = min(size, 20 + _EOCD.size + 0xFFFF)  # zip64 locator, end record, longest comment
    handle.seek(size - tail_len)
    tail = handle.read(tail_len)
    at = len(tail) - _EOCD.size  # where zipfile looks first: a record without comment at the very end
    if not (tail[at:at + 4] == b"PK\x05\x06" and tail.endswith(b"\0\0")):
        at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < _EOCD.size:
        return  # no end record: zipfile refuses the file
    if at >= 20 and tail[at - 20:at - 16] == b"PK\x06\x07":
        raise ModelError(f"{path}: a zip64 archive, which a model's arrays never need")
    entries, directory_bytes = _EOCD.unpack_from(tail, at)[4:6]
    if entries > MAX_ARRAYS or directory_bytes > _MAX_DIRECTORY_BYTES:
        raise ModelError(f"{path}: the archive lists {entries} members in {directory_bytes} bytes, more than the "
                         f"{MAX_ARRAYS} arrays a model may hold")
    handle.seek(0)


def _read_members(archive: zipfile.ZipFile, path: Path) -> dict[str, np.ndarray]:
    infos = archive.infolist()
    if len(infos) > MAX_ARRAYS:
        raise ModelError(f"{path}: {len(infos)} arrays, more than the {MAX_ARRAYS} a model may hold")
    room = MAX_BYTES + len(infos) * _MAX_NPY_HEADER  # the data, and a header per array
    for info in infos:
        if not info.filename.endswith(".npy"):
            raise ModelError(f"{path}: member {shown(info.filename)} is not an .npy array (an .npz holds only those)")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ModelError(f"{path}: member {shown(info.filename)} is compressed with method {info.compress_type}; "
                             f"numpy writes stored or deflated members only")
        if info.file_size > room:
            raise ModelError(f"{path}: member {shown(info.filename)} declares {info.file_size} bytes, more than a "
                             f"model's arrays may take ({MAX_BYTES} bytes of data in all)")
    declared = sum(info.file_size for info in infos)
    if declared > room:
        raise ModelError(f"{path}: the members declare {declared} bytes in all, more than a model's arrays may take "
                         f"({MAX_BYTES} bytes of data)")
    arrays: dict[str, np.ndarray] = {}
    elements = stored = 0
    for info in infos:
        name = info.filename[:-len(".npy")]
        if name in arrays:
            raise ModelError(f"{path}: array {shown(name)} is in the archive twice")
        with archive.open(info) as member:
            shape, dtype, order = _npy_header(member, path, name)
            count = math.prod(shape)
            nbytes = count * dtype.itemsize
            elements, stored = elements + count, stored + nbytes
            if elements > MAX_ELEMENTS or stored > MAX_BYTES:
                raise ModelError(f"{path}: array {shown(name)} of shape {shown(shape)} takes the arrays past "
                                 f"{MAX_ELEMENTS} numbers or {MAX_BYTES} bytes in all, more than a model may hold")
            if info.file_size != member.tell() + nbytes:
                raise ModelError(f"{path}: array {shown(name)}: its header announces {nbytes} bytes of data, the "
                                 f"archive holds {info.file_size - member.tell()}")
            data = member.read(nbytes)
        if len(data) != nbytes:
            raise ModelError(f"{path}: array {shown(name)} is cut short ({len(data)} of {nbytes} bytes)")
        arrays[name] = np.frombuffer(data, dtype, count).reshape(shape, order=order)
    return arrays


def _npy_header(member, path: Path, name: str) -> tuple[tuple[int, ...], np.dtype, str]:
    """``(shape, dtype, order)`` of an ``.npy`` stream, read and checked before its data."""
    try:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
        else:
            raise ModelError(f"{path}: array {shown(name)} is in .npy format {version[0]}.{version[1]}; numpy "
                             f"writes arrays of numbers in 1.0 or 2.0")
    except ModelError:
        raise
    except ValueError as exc:  # a wrong magic string, a header too long or not a literal
        raise ModelError(f"{path}: member {shown(name + '.npy')} is not a readable .npy array ({exc})") from None
    if dtype.kind not in "fiu":  # object arrays would be unpickled; structured ones are no weights
        raise ModelError(f"{path}: refused: array {shown(name)} is of dtype {dtype}, not numbers (models are read "
                         f"without unpickling)")
    if any(n < 0 for n in shape):
        raise ModelError(f"{path}: array {shown(name)} has the shape {shown(shape)}")
    return shape, dtype, "F" if fortran else "C"


def _layers(network: Any, arrays: dict, obs_space, act_space, label: str, npz: str) -> list:
    if not isinstance(network, dict):
        raise ModelError(f"{label}: network must be an object")
    _only(network, {"layers"}, f"{label}: network")
    specs = network.get("layers")
    if not isinstance(specs, list) or not specs or len(specs) > MAX_ARRAYS // 2:
        raise ModelError(f"{label}: network.layers must be a list of 1 to {MAX_ARRAYS // 2} layers")
    width = obs_space.shape[0]
    out = []
    as_float32: dict[str, np.ndarray] = {}  # each array converted once, however many layers share it
    for k, spec in enumerate(specs):
        where = f"{label}: network.layers[{k}]"
        if not isinstance(spec, dict):
            raise ModelError(f"{where} must be an object")
        _only(spec, {"weight", "bias", "activation"}, where)
        activation = spec.get("activation")
        if not (activation is None or isinstance(activation, str)) or activation not in ACTIVATIONS:
            raise ModelError(f"{where}.activation must be one of 'tanh', 'relu' or null, got {shown(activation)}")
        pair = []
        for key in ("weight", "bias"):
            name = spec.get(key)
            if not isinstance(name, str) or name not in arrays:
                raise ModelError(f"{where}.{key} names array {shown(name)}, which {npz} does not hold")
            if name not in as_float32:
                arr = arrays[name].astype(np.float32)
                if not np.isfinite(arr).all():
                    raise ModelError(f"{npz}: array {name!r} holds values that are not finite")
                as_float32[name] = arr
            pair.append((name, as_float32[name]))
        (wname, weight), (bname, bias) = pair
        if weight.ndim != 2 or weight.shape[1] != width:
            raise ModelError(f"{npz}: array {wname!r} has shape {weight.shape}, layer {k} needs (units, {width})")
        if bias.shape != (weight.shape[0],):
            raise ModelError(f"{npz}: array {bname!r} has shape {bias.shape}, layer {k} needs ({weight.shape[0]},)")
        out.append((weight, bias, activation))
        width = weight.shape[0]
    need = act_space.n if hasattr(act_space, "n") else act_space.shape[0]
    if width != need:
        raise ModelError(f"{label}: the network gives {width} outputs, the action space {act_space} needs {need}")
    return out


# ---------------------------------------------------------------------------------------- writing

def save_model(stem: str | os.PathLike, layers: list[dict], arrays: dict[str, np.ndarray], observation_space,
               action_space, env: dict, framework: str, algorithm: str, training: dict | None = None) -> Path:
    """Write ``<stem>.npz`` and ``<stem>.json`` (each to a temporary file, then renamed) and check
    that they load. Returns the ``.npz`` path."""
    npz_path, json_path = model_paths(stem)
    meta = {"format": FORMAT, "version": VERSION, "framework": framework, "algorithm": algorithm,
            "observation_space": space_to_json(observation_space), "action_space": space_to_json(action_space),
            "network": {"layers": layers}, "env": _jsonable(env), "training": _jsonable(training or {})}
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    clean = {name: np.ascontiguousarray(arr, dtype=np.float32) for name, arr in arrays.items()}
    with atomic_output(npz_path) as tmp:
        np.savez(tmp, **clean)
    with atomic_output(json_path) as tmp:
        tmp.write_text(json.dumps(meta, indent=2), encoding="utf-8")
    load_model(npz_path)  # what was written reads back
    return npz_path


def _jsonable(value: Any) -> Any:
    """Tuples as lists, NumPy scalars as numbers: the settings as JSON can hold them."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def torch_mlp_layers(named_modules: Iterable[tuple[str, Any]]) -> list[dict]:
    """The ``network.layers`` of a chain of named torch modules (each ``(state_dict prefix,
    module)``) made of ``Linear``, ``Tanh``, ``ReLU``, ``Identity`` and ``Sequential``; the arrays
    keep the modules' ``state_dict`` names. Anything else raises :class:`ModelError` (the network is
    not a perceptron this format describes)."""
    import torch.nn as nn

    flat: list[tuple[str, Any]] = []

    def walk(name: str, module) -> None:
        if isinstance(module, nn.Sequential):
            for child_name, child in module.named_children():
                walk(f"{name}.{child_name}", child)
        elif not isinstance(module, nn.Identity):
            flat.append((name, module))

    for name, module in named_modules:
        walk(name, module)
    layers: list[dict] = []
    for name, module in flat:
        if isinstance(module, nn.Linear) and module.bias is not None:
            layers.append({"weight": f"{name}.weight", "bias": f"{name}.bias", "activation": None})
        elif isinstance(module, (nn.Tanh, nn.ReLU)):
            if not layers or layers[-1]["activation"] is not None:
                raise ModelError(f"{name}: an activation that follows no linear layer")
            layers[-1]["activation"] = "tanh" if isinstance(module, nn.Tanh) else "relu"
        else:
            raise ModelError(f"{name}: a {type(module).__name__}, which weights-only models do not describe "
                             f"(only Linear layers with a bias, Tanh and ReLU)")
    if not layers:
        raise ModelError("the network has no linear layer")
    return layers


def check_same_actions(network: PolicyNetwork, predict, samples: int = 512, seed: int = 0) -> None:
    """Raise :class:`ModelError` unless ``network`` takes the actions ``predict`` (the framework's
    greedy action of ``(K, D)`` observations) takes, on ``samples`` seeded random observations
    (continuous actions within 1e-5)."""
    space = network.observation_space
    low = np.where(np.isfinite(space.low), space.low, -10.0)
    high = np.where(np.isfinite(space.high), space.high, 10.0)
    obs = np.random.default_rng(seed).uniform(low, high, (samples, space.shape[0])).astype(np.float32)
    ours, theirs = network.act(obs), np.asarray(predict(obs))
    same = np.array_equal(ours, theirs.reshape(ours.shape)) if ours.ndim == 1 else \
        np.allclose(ours, theirs.reshape(ours.shape), atol=1e-5)
    if not same:
        raise ModelError(f"{network.path}: the weights-only network does not act as the original model; "
                         f"its architecture is not one this format describes")


# ---------------------------------------------------------------------------------------- as a policy

class WeightsPolicy(Policy):
    """A weights-only model as a policy: the shared network acts for each drone from its own
    observation (greedy actions). Refuses an env whose spaces or decision period differ from the
    model's (see :func:`mset_env.policies.policy.check_trained_model`)."""

    name = "model"

    def __init__(self, path: str | os.PathLike) -> None:
        self.network = load_model(path)
        self.path = self.network.path
        self.flies_in = flight_settings(self.network.env)

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped
        check_trained_model(self.env, self.network.observation_space, self.network.action_space,
                            self.network.env, self.path, self.insist)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        agents = list(observations)
        actions = self.network.act(np.stack([observations[a] for a in agents]))
        if actions.ndim == 1:
            return {a: int(actions[i]) for i, a in enumerate(agents)}
        return {a: actions[i] for i, a in enumerate(agents)}


def load_weights_policy(path: str, trust: bool = False, **kwargs) -> WeightsPolicy | None:
    """A :class:`WeightsPolicy` when ``path`` names a weights-only model, else None (``trust`` is
    not needed: loading reads numbers only)."""
    if not is_model(path):
        return None
    if kwargs:
        raise ValueError(f"{path}: a model takes no options, got {', '.join(sorted(kwargs))}")
    return WeightsPolicy(path)


SHIPPED = Path(__file__).parent.parent / "trained"  # the package's own trained models


def shipped_model(name: str) -> WeightsPolicy:
    """The package's trained model ``name`` (``mset_env/trained/<name>.npz`` + ``.json``) as a policy."""
    policy = WeightsPolicy(SHIPPED / f"{name}.npz")
    policy.name = name
    return policy


def ppo_testbed() -> WeightsPolicy:
    """``ppo-testbed``: the SB3 recipe's model (``mset_env.train.sb3.RECIPE``), trained on testbed
    maps of mission seeds 0..999 with 1 to 4 drones; it flies the whole mission in waypoint mode
    (its ``flies_in``). Regenerate it with ``python scripts/train_testbed.py``."""
    return shipped_model("ppo-testbed")


def ppo_testbed_safe() -> WeightsPolicy:
    """``ppo-testbed-safe``: the safe recipe's model (``mset_env.train.sb3.SAFE_RECIPE``: PPO-Lagrangian,
    seed 0), on the same maps and drone counts as ``ppo-testbed``. Regenerate it with
    ``python scripts/train_safe.py --ship``."""
    return shipped_model("ppo-testbed-safe")


def ppo_swarm() -> WeightsPolicy:
    """``ppo-swarm``: the swarm-scale recipe's model (``mset_env.train.sb3.SWARM_RECIPE``, seed 0):
    the size-free observation, trained on the testbed with 1-4 drones and M-SET's random maps of
    2x3, 3x3 and 4x4 cells with up to 16. Regenerate it with
    ``python scripts/train_safe.py --recipe swarm --seeds 0 --ship``."""
    return shipped_model("ppo-swarm")
