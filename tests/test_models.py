"""Weights-only models: they load and fly without trust; anything that can run code needs it."""

from __future__ import annotations

import base64
import json
import pickle
import sys
import zipfile

import numpy as np
import pytest

import mset_env
from mset_env.baselines.policy import UntrustedModelError, make_policy, run_episode
from mset_env.cli import main
from mset_env.models import ModelError, load_model, save_model


class _Touch:
    """Unpickling this creates the file ``path`` (what a hostile model file could do instead)."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _crafted_sb3_zip(path, sentinel):
    """A zip laid out as SB3 saves a model, whose data unpickles a :class:`_Touch`."""
    payload = base64.b64encode(pickle.dumps(_Touch(sentinel))).decode()
    data = {"observation_space": {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": payload},
            "policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": payload}}
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("data", json.dumps(data))
        archive.writestr("policy.pth", b"")
        archive.writestr("_stable_baselines3_version", "2.4.0")
    return path


def _tiny_model(tmp_path, action_mode="waypoint"):
    """A weights-only model of a two-layer perceptron fitting the testbed's waypoint env, seeded."""
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode=action_mode)
    obs_space, act_space = env.observation_space("drone_0"), env.action_space("drone_0")
    d = obs_space.shape[0]
    out = act_space.n if action_mode == "waypoint" else 2
    rng = np.random.default_rng(0)
    arrays = {"h.weight": rng.normal(size=(16, d)), "h.bias": rng.normal(size=16),
              "o.weight": rng.normal(size=(out, 16)), "o.bias": rng.normal(size=out), "value.weight": np.ones((1, 16))}
    layers = [{"weight": "h.weight", "bias": "h.bias", "activation": "tanh"},
              {"weight": "o.weight", "bias": "o.bias", "activation": None}]
    return save_model(tmp_path / "tiny", layers, arrays, obs_space, act_space, {"action_repeat": 1}, "test", "none")


def test_a_crafted_sb3_zip_is_refused_without_trust_and_runs_nothing(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    sentinel = tmp_path / "sentinel"
    model = _crafted_sb3_zip(tmp_path / "model.zip", sentinel)
    with pytest.raises(UntrustedModelError, match=r"model.zip: an SB3 model file unpickles its data.*trust=True"):
        make_policy(str(model))
    assert main(["run", "--policy", str(model), "--drones", "2"]) == 2
    assert "--trust-model" in capsys.readouterr().err
    assert main(["bench", "--methods", str(model), "--drones", "1", "--maps", "1", "--out", str(tmp_path / "b")]) == 2
    assert not sentinel.exists()
    # The file is really hostile: trusted, loading it runs its code (which is why trust is asked for).
    with pytest.raises(Exception):
        make_policy(str(model), trust=True)
    assert sentinel.exists()


def test_an_npz_that_carries_a_pickle_is_refused(tmp_path):
    model = _tiny_model(tmp_path)
    sentinel = tmp_path / "sentinel"
    hostile = np.empty(1, dtype=object)
    hostile[0] = _Touch(sentinel)
    with np.load(model, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(model, **arrays, extra=hostile)  # np.save pickles object arrays
    with pytest.raises(ModelError, match=r"tiny.npz: refused: .*allow_pickle"):
        make_policy(str(model))
    assert not sentinel.exists()


def test_an_unregistered_entry_point_needs_trust_and_is_not_imported(tmp_path, monkeypatch):
    sentinel = tmp_path / "sentinel"
    (tmp_path / "hostile_policy.py").write_text(f"open({str(sentinel)!r}, 'w').close()\n"
                                                "from mset_env.baselines.policy import RandomPolicy as factory\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(UntrustedModelError, match="'hostile_policy:factory': making this policy imports"):
        make_policy("hostile_policy:factory")
    assert not sentinel.exists() and "hostile_policy" not in sys.modules
    assert make_policy("hostile_policy:factory", trust=True).name == "random"
    assert sentinel.exists()
    assert make_policy("random").name == "random"  # registered names need no trust


@pytest.mark.parametrize("action_mode", ["waypoint", "velocity"])
def test_a_weights_only_model_flies_with_numpy_alone(tmp_path, action_mode):
    path = _tiny_model(tmp_path, action_mode)
    network = load_model(path)
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode=action_mode)
    obs, _ = env.reset(seed=0)
    x = np.stack(list(obs.values()))
    with np.load(path) as data:
        h = np.tanh(x @ data["h.weight"].T.astype(np.float32) + data["h.bias"].astype(np.float32))
        out = h @ data["o.weight"].T.astype(np.float32) + data["o.bias"].astype(np.float32)
    expected = np.argmax(out, axis=1) if action_mode == "waypoint" else np.clip(out, -1, 1)
    np.testing.assert_allclose(network.act(x), expected, atol=1e-6)
    for spec in (path, path.with_suffix(".json")):  # either file names the model
        report = run_episode(mset_env.parallel_env("testbed", n_drones=2, action_mode=action_mode, max_cycles=30),
                             make_policy(str(spec)), seed=0)
        assert report.duration_s > 0


def _tamper(path, edit):
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format="pickle"), "format is 'pickle'"),
    (lambda m: m.update(version=2), "version 2 is not one this installation reads"),
    (lambda m: m.update(hook="os.system"), "unknown key 'hook'"),
    (lambda m: m.pop("network"), "missing key 'network'"),
    (lambda m: m["network"]["layers"][0].update(activation="eval"), r"layers\[0\].activation must be one of"),
    (lambda m: m["network"]["layers"][1].update(weight="h.weight"), r"array 'h.weight' has shape \(16, \d+\), layer 1"),
    (lambda m: m["network"]["layers"][0].update(bias="missing"), "names array 'missing', which .*tiny.npz does not hold"),
    (lambda m: m["action_space"].update(n=3), "the network gives 8 outputs"),
    (lambda m: m["observation_space"].update(shape=[5]), "observation_space.low must be a list of 5 numbers"),
    (lambda m: m["observation_space"].update(low="zeros"), r"observation_space.low must be a list of \d+ numbers"),
    (lambda m: m["action_space"].update(type="Tuple"), "action_space.type must be 'Box' or 'Discrete'"),
    (lambda m: m["action_space"].update(n=True), "action_space.n must be an integer >= 1"),
])
def test_a_tampered_description_is_refused_naming_file_and_entry(tmp_path, edit, message):
    path = _tiny_model(tmp_path)
    _tamper(path, edit)
    with pytest.raises(ModelError, match=r"tiny\.(json|npz).*" + message):
        load_model(path)


def test_bad_arrays_and_files_are_refused(tmp_path):
    path = _tiny_model(tmp_path)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    np.savez(path, **{**arrays, "h.bias": np.full(16, np.nan)})
    with pytest.raises(ModelError, match="array 'h.bias' holds values that are not finite"):
        load_model(path)
    path.write_bytes(b"\x00garbage")
    with pytest.raises(ModelError, match="tiny.npz: not a readable .npz archive"):
        load_model(path)
    path.with_suffix(".json").write_bytes(b"\xff\xfe")
    with pytest.raises(ModelError, match="tiny.json: not a readable JSON"):
        load_model(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ValueError, match="not a model file this installation can load"):
        make_policy(str(path))


def test_an_sb3_model_exports_to_weights_that_act_alike(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from mset_env.train_sb3 import SB3Config, make_ppo, make_vec_env

    for mode in ("waypoint", "velocity"):
        venv = make_vec_env(SB3Config(n_drones=(2,), worlds_per_size=1, action_mode=mode))
        model = make_ppo(SB3Config(seed=1), venv)
        source = tmp_path / f"{mode}.zip"
        model.save(source)
        with pytest.raises(SystemExit):
            main(["export-model", str(source), str(tmp_path / mode)])  # --trust-model is required
        assert main(["export-model", str(source), str(tmp_path / mode), "--trust-model"]) == 0
        network = load_model(tmp_path / mode)
        obs = venv.reset()
        expected = model.predict(obs, deterministic=True)[0]
        if mode == "waypoint":
            assert np.array_equal(network.act(obs), expected)
        else:
            np.testing.assert_allclose(network.act(obs), expected, atol=1e-5)
        venv.close()
