"""Weights-only models: they load and fly without trust; anything that can run code needs it."""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import struct
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

import mset_env
from mset_env.policies.policy import UntrustedModelError, make_policy, run_episode
from mset_env.policies import models
from mset_env.cli import main
from mset_env.policies.models import ModelError, load_model, save_model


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
    with pytest.raises(ModelError, match=r"tiny.npz: refused: array 'extra' is of dtype object, not numbers"):
        make_policy(str(model))
    assert not sentinel.exists()


def test_an_unregistered_entry_point_needs_trust_and_is_not_imported(tmp_path, monkeypatch):
    sentinel = tmp_path / "sentinel"
    (tmp_path / "hostile_policy.py").write_text(f"open({str(sentinel)!r}, 'w').close()\n"
                                                "from mset_env.policies.policy import RandomPolicy as factory\n")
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
    (lambda m: m["action_space"].update(n=True), r"action_space.n must be an integer in 1\.\.1000000, got True"),
    (lambda m: m["action_space"].update(n=10**30), r"action_space.n must be an integer in 1\.\.1000000, got 10{30}"),
    (lambda m: m["action_space"].update(start=10**30), r"action_space.start must be an integer in -2147483648\.\."),
    (lambda m: m["observation_space"].update(shape=[10**30]),
     r"observation_space.shape\[0\] must be an integer in 1\."),
    (lambda m: m["observation_space"]["low"].__setitem__(0, 10**400),
     r"observation_space.low: 10{20}.* beyond the float32"),
    (lambda m: m["network"]["layers"][0].update(activation=["tanh"]), r"activation must be one of .*got \['tanh'\]"),
    (lambda m: m["network"].update(layers=m["network"]["layers"] * 1000), "network.layers must be a list of 1 to 128"),
    (lambda m: m.update(version=True), "version True is not one this installation reads"),
    (lambda m: m.update(version=1.0), "version 1.0 is not one this installation reads"),
])
def test_a_tampered_description_is_refused_naming_file_and_entry(tmp_path, edit, message):
    path = _tiny_model(tmp_path)
    _tamper(path, edit)
    with pytest.raises(ModelError, match=r"tiny\.(json|npz).*" + message):
        load_model(path)


@pytest.mark.parametrize("edit, limit, message", [
    (lambda text: text.replace('"version": 1,', '"version": 1, "version": 1,'), None, "key 'version' is given twice"),
    (lambda text: text.replace('"training": {}', '"training": ' + "[" * 100_000 + "]" * 100_000), None,
     r"cannot read the model description \(JSON nested too deeply\)"),
    (lambda text: text, 1000, r"cannot read the model description \(larger than the 1000 bytes limit\)"),
])
def test_a_description_that_json_reads_loosely_is_refused(tmp_path, monkeypatch, edit, limit, message):
    path = _tiny_model(tmp_path)
    meta = path.with_suffix(".json")
    text = meta.read_text()
    meta.write_text(edit(text))
    assert meta.read_text() != text or limit
    if limit:
        monkeypatch.setattr(models, "MAX_JSON_BYTES", limit)
    with pytest.raises(ModelError, match=r"tiny\.json: " + message):
        load_model(path)


def _npy(shape, descr="<f4", data=b"") -> bytes:
    """An .npy file: a header announcing ``shape`` of ``descr``, then ``data``."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    return buffer.getvalue() + data


def _archive(path, members: dict, method=zipfile.ZIP_DEFLATED):
    with zipfile.ZipFile(path, "w", method) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _declare(path, size: int):
    """Make every member of the zip at ``path`` declare ``size`` bytes once decompressed (its local
    header and its directory entry), as a zip bomb does, without writing them."""
    data = bytearray(path.read_bytes())
    for signature, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        at = data.find(signature)
        while at >= 0:
            data[at + offset:at + offset + 4] = struct.pack("<L", size)
            at = data.find(signature, at + 4)
    path.write_bytes(bytes(data))


FOUR = _npy((4,), data=bytes(16))


@pytest.mark.parametrize("make, message", [
    (lambda p: _declare(_archive(p, {"a.npy": FOUR}), 2_400_000_128), "member 'a.npy' declares 2400000128 bytes"),
    (lambda p: _declare(_archive(p, {f"a{i}.npy": FOUR for i in range(20)}), 160_000_128),
     "the members declare 3200002560 bytes in all"),
    (lambda p: _archive(p, {"a.npy": _npy((10**15,))}),
     r"array 'a' of shape \(1000000000000000,\) takes the arrays past"),
    (lambda p: _archive(p, {"hello.txt": b"hi", "a.npy": FOUR}), "member 'hello.txt' is not an .npy array"),
    (lambda p: _archive(p, {f"a{i}.npy": FOUR for i in range(300)}), "the archive lists 300 members"),
    (lambda p: _archive(p, {"a.npy": FOUR}, zipfile.ZIP_BZIP2), "member 'a.npy' is compressed with method 12"),
    (lambda p: _archive(p, {"a.npy": _npy((2,), "|O", bytes(16))}), "refused: array 'a' is of dtype object"),
    (lambda p: _archive(p, {"a.npy": _npy((2,), [("x", "<f4")], bytes(8))}), "refused: array 'a' is of dtype"),
    (lambda p: _archive(p, {"a.npy": _npy((4,), data=bytes(8))}),
     "its header announces 16 bytes of data, the archive holds 8"),
    (lambda p: _archive(p, {"a.npy": b"not an array"}), "member 'a.npy' is not a readable .npy array"),
    (lambda p: _archive(p, {"a.npy": FOUR.replace(b"\x01\x00", b"\x03\x00", 1)}), "is in .npy format 3.0"),
])
def test_a_hostile_archive_is_refused_before_its_data_is_read(tmp_path, make, message):
    path = _tiny_model(tmp_path)
    make(path)
    tracemalloc.start()
    try:
        with pytest.raises(ModelError, match=r"tiny\.npz: .*" + message):
            load_model(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, f"loading took {peak / 2**20:.0f} MiB"


def test_the_arrays_together_are_bounded_not_only_each(tmp_path, monkeypatch):
    path = _tiny_model(tmp_path)
    _archive(path, {f"a{i}.npy": _npy((1000,), data=bytes(4000)) for i in range(3)})
    monkeypatch.setattr(models, "MAX_ELEMENTS", 2500)  # each array is within it, the three are not
    with pytest.raises(ModelError, match=r"array 'a2' of shape \(1000,\) takes the arrays past 2500 numbers"):
        load_model(path)


def test_a_damaged_archive_loads_or_raises_a_model_error_only(tmp_path):
    path = _tiny_model(tmp_path)
    good = path.read_bytes()
    with zipfile.ZipFile(path) as archive:  # the bytes a reader interprets: headers and the directory
        hot = [i for info in archive.infolist() for i in range(info.header_offset, info.header_offset + 250)]
    hot += range(len(good) - 1500, len(good))
    rng = np.random.default_rng(0)
    outcomes = {"loaded": 0, "refused": 0}
    for trial in range(400):
        data = bytearray(good)
        if trial % 4 == 0:
            data = data[:rng.integers(len(data))]
        else:
            for _ in range(rng.integers(1, 3)):
                data[hot[rng.integers(len(hot))]] = rng.integers(256)
        path.write_bytes(bytes(data))
        try:
            load_model(path)
            outcomes["loaded"] += 1
        except ModelError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 200 and outcomes["loaded"] > 0, outcomes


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
    with pytest.raises(ModelError, match="tiny.json: not a text file"):
        load_model(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ValueError, match="not a model file this installation can load"):
        make_policy(str(path))


@pytest.mark.parametrize("action_mode, edit, message", [
    ("waypoint", lambda m: m["env"].update(action_repeat="1"),
     "the model's training setting action_repeat is '1', not a whole number >= 1"),
    ("waypoint", lambda m: m["env"].update(action_repeat=1.0), "the model's training setting action_repeat is 1.0, not"),
    ("waypoint", lambda m: m["env"].update(action_repeat=True), "the model's training setting action_repeat is True, not"),
    ("waypoint", lambda m: m["action_space"].update(start=-3),
     r"the model acts in Discrete\(8, start=-3\), the environment expects Discrete\(8\)"),
    ("velocity", lambda m: m["action_space"].update(low=[-2.0, -2.0]),
     r"the model acts in Box\(-2.0, 1.0, \(2,\), float32\), the environment expects Box\(-1.0, 1.0"),
])
def test_a_model_for_another_decision_period_or_action_space_is_refused_before_it_flies(tmp_path, action_mode, edit,
                                                                                          message):
    path = _tiny_model(tmp_path, action_mode)
    _tamper(path, edit)
    policy = make_policy(str(path))  # the files are well formed
    env = mset_env.parallel_env("testbed", n_drones=2, action_mode=action_mode)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"tiny\.npz: " + message):
        policy.reset(env, seed=0)


def test_export_model_names_a_missing_source_and_an_unwritable_output(tmp_path, capsys):
    missing = tmp_path / "nope.zip"
    assert main(["export-model", str(missing), str(tmp_path / "out"), "--trust-model"]) == 2
    assert capsys.readouterr().err == f"mset export-model: {missing}: no such file or folder\n"
    with pytest.raises(ValueError, match="runs/nope/model.npz: no such file or folder"):
        make_policy("runs/nope/model.npz")
    with pytest.raises(ValueError, match="unknown policy 'teleport'"):
        make_policy("teleport")
    pytest.importorskip("stable_baselines3")
    from mset_env.train.sb3 import SB3Config, make_ppo, make_vec_env

    venv = make_vec_env(SB3Config(n_drones=(2,), worlds_per_size=1, action_mode="waypoint"))
    source = tmp_path / "source.zip"
    make_ppo(SB3Config(seed=1), venv).save(source)
    venv.close()
    (tmp_path / "afile").write_text("")
    targets = [tmp_path / "afile" / "x"] + ([Path("/proc/exported")] if os.path.isdir("/proc/self") else [])
    for target in targets:
        assert main(["export-model", str(source), str(target), "--trust-model"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"mset export-model: cannot write the model {target}.npz: ") and err.count("\n") == 1, err
    assert main(["export-model", str(source), str(tmp_path / "ok"), "--trust-model"]) == 0
    assert load_model(tmp_path / "ok").action_space.n == 8


def test_an_sb3_model_exports_to_weights_that_act_alike(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from mset_env.train.sb3 import SB3Config, make_ppo, make_vec_env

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
