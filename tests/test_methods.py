"""The method registry (kinofleet.methods): lookup, the protocol's shape; loading any model folder by its format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kinofleet import methods
from kinofleet.baselines import anycar as anycar_baseline
from kinofleet.baselines import maml as maml_baseline
from kinofleet.data.transitions import Normalization
from kinofleet.errors import KinofleetError
from kinofleet.methods import NewVehicle, anycar, car, check_model_out, kinodynamics, maml
from kinofleet.models.anycar import FORMAT as ANYCAR_FORMAT
from kinofleet.models.folders import FORMATS, load_folder
from kinofleet.models.kinodynamics import KinodynamicsConfig, KinodynamicsModel


def _norm() -> Normalization:
    return Normalization(np.zeros(4), np.ones(4), np.zeros(2), np.ones(2), np.zeros(6), np.ones(6))


def _config(tmp_path, name: str, **meta):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(meta))
    return folder


def test_registry_names_and_order():
    assert list(methods.METHODS) == ["kinodynamics", "car", "maml", "anycar", "bicycle", "kinofleet", "mlp", "oracle"]
    assert methods.pretrained_methods() == ("maml", "anycar")
    assert methods.get("scratch") is kinodynamics and methods.get("anycar") is anycar
    with pytest.raises(
        KinofleetError,
        match="method 'reptile': expected one of kinodynamics, car, maml, anycar, bicycle, kinofleet, mlp, oracle",
    ):
        methods.get("reptile")


@pytest.mark.parametrize("method", list(methods.METHODS.values()), ids=list(methods.METHODS))
def test_every_method_implements_the_protocol(method):
    assert isinstance(method.name, str) and methods.METHODS[method.name] is method
    assert isinstance(method.formats, tuple) and method.formats
    for fn in ("adapt", "cell"):
        assert callable(getattr(method, fn)), fn
    pre = method.pretraining
    if pre is not None:
        assert "quick" in pre.profiles and "paper" in pre.profiles and callable(pre.run)


def test_pretraining_steps_are_the_profiles_budgets():
    assert maml.pretraining.steps("quick") == maml_baseline.PROFILES["quick"].meta_iterations
    assert anycar.pretraining.steps("paper") == anycar_baseline.PROFILES["paper"].steps
    assert maml.pretraining.label == "MAML meta-initialisation"
    assert anycar.pretraining.label == "pre-trained AnyCar"


def test_every_method_writes_a_format_that_loads():
    for method in methods.METHODS.values():
        assert set(method.formats) <= set(FORMATS), method.name


def test_load_reports_a_missing_or_malformed_folder(tmp_path):
    with pytest.raises(KinofleetError, match="does not exist"):
        load_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(KinofleetError, match=r"config.json: missing"):
        load_folder(tmp_path / "empty")
    folder = _config(tmp_path, "a", format=ANYCAR_FORMAT, format_version=1)
    with pytest.raises(KinofleetError, match=str(folder / "config.json")):
        load_folder(folder)


def test_an_unknown_folder_lists_every_accepted_format(tmp_path):
    for name, meta in (("x", {"format": "pacejka-model"}), ("y", {"weights": 1})):
        with pytest.raises(KinofleetError) as e:
            load_folder(_config(tmp_path, name, **meta))
        assert str(tmp_path / name / "config.json") in str(e.value) and "\n" not in str(e.value)
        for fmt in FORMATS:
            assert fmt in str(e.value)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    with pytest.raises(KinofleetError, match="expected a 'format' of kinofleet-kinodynamics-model"):
        load_folder(tmp_path / "bad")


def test_a_saved_kinodynamics_folder_loads_by_its_format(tmp_path):
    torch.manual_seed(0)
    model = KinodynamicsModel(KinodynamicsConfig(dropout=0.0), _norm()).eval()
    model.save(tmp_path / "m", record={"method": "maml"})
    loaded = load_folder(tmp_path / "m")
    assert loaded.history == 0 and loaded.meta["method"] == "maml"
    s, a = torch.randn(5, 4), torch.randn(5, 2)
    torch.testing.assert_close(loaded.model(s, a), model(s, a), rtol=0, atol=0)
    again, meta, history = load_folder(tmp_path / "m")  # unpacks as (model, meta, history)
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
