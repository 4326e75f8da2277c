"""Model files (strict loading), the shipped models, and the train-observer CLI on a tiny dataset."""

import json

import numpy as np
import pytest

from sim_bridge.cli import main as sim_bridge_main
from companion.config import EXIT_CONFIG_ERROR
from companion.estimation import (FORMAT_VERSION, ModelFileError, build_observer, load_model, load_observer,
                                  save_model)
from companion.estimation.model_io import models_dir
from companion.vehicle import load_vehicle

P = load_vehicle("f450")


@pytest.mark.parametrize("name, hidden", [("mlnn_f450", (10, 12, 12, 20)), ("slnn_f450", (20,))])
def test_shipped_models_load(name, hidden):
    net, variant, lag, meta = load_model(models_dir() / f"{name}.npz")
    assert net.hidden == hidden and variant == name.split("_")[0]
    assert lag == P.motor_time_constant_s
    assert meta["training"]["rows"] > 1000


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(tmp_path, change):
    src = models_dir() / "mlnn_f450.npz"
    arrays = _arrays(src)
    change(arrays)
    out = tmp_path / "bad.npz"
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("change, key, words", [
    (lambda a: a.pop("W2"), "W2", "missing key"),
    (lambda a: a.pop("in_scale"), "in_scale", "missing key"),
    (lambda a: a.update(format_version=np.array(FORMAT_VERSION + 1)), "format_version", "reads version"),
    (lambda a: a.update(W1=np.zeros((3, 3))), "W1", "shape"),
    (lambda a: a.update(b0=np.full(10, np.nan)), "b0", "non-finite"),
    (lambda a: a.update(variant=np.array("slnn")), "sizes", "do not match variant"),
    (lambda a: a.update(variant=np.array("deep")), "variant", "not one of"),
    (lambda a: a.update(out_scale=np.array([1.0, 0.0, 1.0])), "out_scale", "positive"),
    (lambda a: a.update(input_names=np.array(["a"] * 13)), "input_names", "differ"),
    (lambda a: a.update(W9=np.zeros((3, 3))), "W9", "beyond"),
])
def test_bad_model_files_name_file_and_key(tmp_path, change, key, words):
    path = _rewrite(tmp_path, change)
    with pytest.raises(ModelFileError) as exc:
        load_model(path)
    assert exc.value.key == key and words in str(exc.value) and str(path) in str(exc.value)


def test_missing_and_garbage_files(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        load_observer(tmp_path / "nope.npz", P)
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(ModelFileError, match="readable"):
        load_model(junk)


def test_save_load_round_trip(tmp_path):
    net, variant, lag, meta = load_model(models_dir() / "slnn_f450.npz")
    out = save_model(tmp_path / "x.npz", net, variant, lag, {"note": "copy"})
    net2, variant2, lag2, meta2 = load_model(out)
    assert variant2 == variant and lag2 == lag and meta2 == {"note": "copy"}
    for a, b in zip(net.Wa, net2.Wa):
        assert np.array_equal(a, b)
    x = np.linspace(-1, 1, 13)
    assert np.array_equal(net.forward(x).copy(), net2.forward(x).copy())


def test_factory_from_config_section():
    obs = build_observer({"model": "slnn_f450", "gamma": 80.0, "beta": 1600.0}, P)
    assert obs.variant == "slnn" and obs.gamma == 80.0 and obs.beta == 1600.0
    assert build_observer(None, P).variant == "mlnn"       # default: the shipped MLNN, paper gains


def test_train_cli_tiny_dataset_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "tiny.npz"
    rc = sim_bridge_main(["train-observer", "--scenario", "hover", "--duration", "3", "--seeds", "1",
                         "--synthetic", "2", "--epochs", "2", "--variant", "slnn", "--out", str(out)])
    assert rc == 0
    net, variant, lag, meta = load_model(out)
    assert variant == "slnn" and meta["scenarios"] == ["hover"]
    assert meta["training"]["epochs"] == 2 and meta["training"]["rows"] > 100
    err = capsys.readouterr().err
    # captured output is no terminal: the epochs' progress line is not drawn (companion/progress.py)
    assert "training slnn for 2 epochs" in err and "ETA" not in err, err
    obs = load_observer(out, P)
    obs.reset((0.0, 0.0, 0.0))
    assert obs.update(0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).healthy
    json.dumps(meta)


@pytest.mark.parametrize("args", [
    ["--epochs", "0"],
    ["--scenario", "no_such_scenario"],
    ["--excitation", "2"],
    ["--settle", "-1"],
])
def test_train_cli_bad_arguments_exit_2(tmp_path, args, capsys):
    rc = sim_bridge_main(["train-observer", *args, "--out", str(tmp_path / "x.npz")])
    assert rc == EXIT_CONFIG_ERROR
    assert "configuration error" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
