"""Weights-only policy models: loading one reads numbers, never runs code from the file.

A model is two files with one stem, written by ``mset train sb3`` (and by ``mset export-model``
from a trusted SB3 or RLlib file):

- ``model.npz``: the policy network's arrays, read with ``numpy.load(..., allow_pickle=False)``
  (so an array of Python objects, the only way an ``.npz`` can carry a pickle, is refused);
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

Everything in both files is checked on loading: known keys and types, finite numbers, array
shapes that chain from the observation size to the action space. Errors name the file and the
entry (:class:`ModelError`).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .baselines.policy import Policy, check_trained_model

__all__ = ["FORMAT", "VERSION", "ModelError", "PolicyNetwork", "model_paths", "is_model", "load_model",
           "save_model", "space_to_json", "torch_mlp_layers", "check_same_actions", "WeightsPolicy", "load_weights_policy"]

FORMAT = "mset-env-policy"
VERSION = 1
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0, dtype=np.float32), None: lambda x: x}
MAX_ARRAYS = 256  # more arrays than any perceptron of the package needs: the file is refused
MAX_ELEMENTS = 50_000_000  # 200 MB of float32 weights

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
        n, start = _integer(data.get("n"), f"{label}.n", 1), _integer(data.get("start", 0), f"{label}.start", None)
        return spaces.Discrete(n, start=start)
    if kind == "Box":
        _only(data, {"type", "shape", "low", "high", "dtype"}, label)
        shape = data.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1):
            raise ModelError(f"{label}.shape must be a list of one integer, got {shape!r}")
        size = _integer(shape[0], f"{label}.shape[0]", 1)
        if data.get("dtype", "float32") != "float32":
            raise ModelError(f"{label}.dtype must be 'float32', got {data.get('dtype')!r}")
        low = _numbers(data.get("low"), size, f"{label}.low", allow_inf=True)
        high = _numbers(data.get("high"), size, f"{label}.high", allow_inf=True)
        if not (low <= high).all():
            raise ModelError(f"{label}: low must not exceed high")
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    raise ModelError(f"{label}.type must be 'Box' or 'Discrete', got {kind!r}")


def _only(data: dict, keys: set, label: str) -> None:
    unknown = sorted(set(data) - keys)
    if unknown:
        raise ModelError(f"{label}: unknown key {unknown[0]!r} (known: {', '.join(sorted(keys))})")


def _integer(value: Any, label: str, minimum: int | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        raise ModelError(f"{label} must be an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    return value


def _numbers(values: Any, size: int, label: str, allow_inf: bool = False) -> np.ndarray:
    if not isinstance(values, list) or len(values) != size:
        raise ModelError(f"{label} must be a list of {size} numbers")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ModelError(f"{label} must hold numbers only")
    arr = np.asarray(values, np.float64)
    if np.isnan(arr).any() or (not allow_inf and np.isinf(arr).any()):
        raise ModelError(f"{label} must be finite numbers")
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
        if not p.is_file():
            raise ModelError(f"{p}: no such model file (a model is model.npz plus model.json)")
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelError(f"{json_path}: not a readable JSON model description ({exc})") from None
    label = str(json_path)
    if not isinstance(meta, dict):
        raise ModelError(f"{label}: the description must be a JSON object")
    _only(meta, _KEYS, label)
    missing = sorted(_REQUIRED - set(meta))
    if missing:
        raise ModelError(f"{label}: missing key {missing[0]!r}")
    if meta["format"] != FORMAT:
        raise ModelError(f"{label}: format is {meta['format']!r}, expected {FORMAT!r}")
    if meta["version"] != VERSION:
        raise ModelError(f"{label}: version {meta['version']!r} is not one this installation reads ({VERSION})")
    for key in ("env", "training"):
        if not isinstance(meta.get(key, {}), dict):
            raise ModelError(f"{label}: {key} must be an object")
    obs_space = _space_from_json(meta["observation_space"], f"{label}: observation_space")
    act_space = _space_from_json(meta["action_space"], f"{label}: action_space")
    arrays = _read_arrays(npz_path)
    layers = _layers(meta["network"], arrays, obs_space, act_space, label, str(npz_path))
    return PolicyNetwork(layers, obs_space, act_space, meta, npz_path)


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
        if len(names) > MAX_ARRAYS:
            raise ModelError(f"{path}: {len(names)} arrays, more than the {MAX_ARRAYS} a model may hold")
        with np.load(path, allow_pickle=False) as data:
            arrays = {}
            for name in data.files:
                arr = data[name]
                if arr.dtype.kind not in "fiu" or arr.size > MAX_ELEMENTS:
                    raise ModelError(f"{path}: array {name!r} is not a numeric array of at most {MAX_ELEMENTS} "
                                     f"numbers ({arr.dtype}, {arr.size} elements)")
                arrays[name] = arr
    except ModelError:
        raise
    except ValueError as exc:  # object arrays: np.load refuses to unpickle them
        raise ModelError(f"{path}: refused: {exc}") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise ModelError(f"{path}: not a readable .npz archive ({exc})") from None
    return arrays


def _layers(network: Any, arrays: dict, obs_space, act_space, label: str, npz: str) -> list:
    if not isinstance(network, dict):
        raise ModelError(f"{label}: network must be an object")
    _only(network, {"layers"}, f"{label}: network")
    specs = network.get("layers")
    if not isinstance(specs, list) or not specs:
        raise ModelError(f"{label}: network.layers must be a non-empty list")
    width = obs_space.shape[0]
    out = []
    for k, spec in enumerate(specs):
        where = f"{label}: network.layers[{k}]"
        if not isinstance(spec, dict):
            raise ModelError(f"{where} must be an object")
        _only(spec, {"weight", "bias", "activation"}, where)
        activation = spec.get("activation")
        if activation not in ACTIVATIONS:
            raise ModelError(f"{where}.activation must be one of 'tanh', 'relu' or null, got {activation!r}")
        pair = []
        for key in ("weight", "bias"):
            name = spec.get(key)
            if not isinstance(name, str) or name not in arrays:
                raise ModelError(f"{where}.{key} names array {name!r}, which {npz} does not hold")
            arr = arrays[name].astype(np.float32)
            if not np.isfinite(arr).all():
                raise ModelError(f"{npz}: array {name!r} holds values that are not finite")
            pair.append((name, arr))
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
    _atomic(npz_path, lambda handle: np.savez(handle, **clean))
    _atomic(json_path, lambda handle: handle.write(json.dumps(meta, indent=2).encode()))
    load_model(npz_path)  # what was written reads back
    return npz_path


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
    model's (see :func:`mset_env.baselines.policy.check_trained_model`)."""

    name = "model"

    def __init__(self, path: str | os.PathLike) -> None:
        self.network = load_model(path)
        self.path = self.network.path

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped
        check_trained_model(self.env, self.network.observation_space, self.network.action_space,
                            self.network.env, self.path)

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
