"""The method registry (kinofleet.methods): lookup, folder dispatch by format and method, the protocol's shape."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kinofleet import methods
from kinofleet.baselines import anycar as anycar_baseline
from kinofleet.baselines import maml as maml_baseline
from kinofleet.baselines.anycar_model import FORMAT as ANYCAR_FORMAT
from kinofleet.dynamics import FORMAT, KinodynamicsConfig, KinodynamicsModel
from kinofleet.errors import KinofleetError
from kinofleet.evaluate import load_scorable
from kinofleet.methods import NewVehicle, anycar, car, check_model_out, kinodynamics, maml
from kinofleet.transitions import Normalization


def _norm() -> Normalization:
    return Normalization(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))


def _config(tmp_path, name: str, **meta):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(meta))
    return folder


def test_registry_names_and_order():
    assert list(methods.METHODS) == ["kinodynamics", "car", "maml", "anycar", "bicycle", "kinofleet", "mlp"]
    assert methods.pretrained_methods() == ("maml", "anycar")
    assert methods.get("scratch") is kinodynamics and methods.get("anycar") is anycar
    with pytest.raises(
        KinofleetError,
        match="method 'reptile': expected one of kinodynamics, car, maml, anycar, bicycle, kinofleet, mlp",
    ):
        methods.get("reptile")


@pytest.mark.parametrize("method", list(methods.METHODS.values()), ids=list(methods.METHODS))
def test_every_method_implements_the_protocol(method):
    assert isinstance(method.name, str) and methods.METHODS[method.name] is method
    assert isinstance(method.formats, tuple) and method.formats
    for fn in ("adapt", "cell", "load"):
        assert callable(getattr(method, fn)), fn
    pre = method.pretraining
    if pre is not None:
        assert "quick" in pre.profiles and "paper" in pre.profiles and callable(pre.run)


def test_pretraining_steps_are_the_profiles_budgets():
    assert maml.pretraining.steps("quick") == maml_baseline.PROFILES["quick"].meta_iterations
    assert anycar.pretraining.steps("paper") == anycar_baseline.PROFILES["paper"].steps
    assert maml.pretraining.label == "MAML meta-initialisation"
    assert anycar.pretraining.label == "pre-trained AnyCar"


def test_folder_dispatch_by_recorded_method_then_format(tmp_path):
    assert methods.method_of_folder(_config(tmp_path, "a", format=ANYCAR_FORMAT)) is anycar
    assert methods.method_of_folder(_config(tmp_path, "m", format=FORMAT, method="maml")) is maml
    # CAR folders record "CAR (paper §III-D)": not a registry name, so the first method reading the format
    assert methods.method_of_folder(_config(tmp_path, "c", format=FORMAT, method="CAR (paper §III-D)")) is kinodynamics
    # a recorded method that does not read the folder's format does not get it
    assert methods.method_of_folder(_config(tmp_path, "x", format=ANYCAR_FORMAT, method="maml")) is anycar
    assert methods.method_of_folder(tmp_path / "missing") is kinodynamics
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    assert methods.method_of_folder(tmp_path / "bad") is kinodynamics


def test_load_reports_a_missing_or_malformed_folder(tmp_path):
    with pytest.raises(KinofleetError, match="does not exist"):
        methods.load(tmp_path / "missing")
    folder = _config(tmp_path, "a", format=ANYCAR_FORMAT, format_version=1)
    with pytest.raises(KinofleetError, match=str(folder / "config.json")):
        methods.load(folder)


def test_a_saved_kinodynamics_folder_loads_through_the_registry(tmp_path):
    torch.manual_seed(0)
    model = KinodynamicsModel(KinodynamicsConfig(dropout=0.0), _norm()).eval()
    model.save(tmp_path / "m", record={"method": "maml"})
    loaded = methods.load(tmp_path / "m")
    assert loaded.history == 0 and loaded.meta["method"] == "maml"
    s, a = torch.randn(5, 4), torch.randn(5, 2)
    torch.testing.assert_close(loaded.model(s, a), model(s, a), rtol=0, atol=0)
    again, meta, history = load_scorable(tmp_path / "m")
    assert history == 0 and meta["method"] == "maml"
    torch.testing.assert_close(again(s, a), model(s, a), rtol=0, atol=0)


def test_methods_refuse_what_they_cannot_adapt_from(tmp_path):
    new = NewVehicle(dataset=None, vehicle="v", trajectories=3)  # checked before the data is touched
    with pytest.raises(KinofleetError, match="knowledge base"):
        car.adapt(new, tmp_path / "out", seed=0)
    with pytest.raises(KinofleetError, match="meta-initialisation"):
        maml.adapt(new, tmp_path / "out", seed=0)
    with pytest.raises(KinofleetError, match="pre-trained"):
        anycar.adapt(new, tmp_path / "out", seed=0)


def test_check_model_out(tmp_path):
    check_model_out(tmp_path / "new")
    check_model_out(tmp_path)  # empty
    (tmp_path / "f").write_text("x")
    with pytest.raises(KinofleetError, match="is a file"):
        check_model_out(tmp_path / "f")
    with pytest.raises(KinofleetError, match="exists and is not empty"):
        check_model_out(tmp_path)
