import math

import pytest

from kinofleet.data.vehicle import (
    CONFIG_RANGES,
    PAPER_NEW,
    PAPER_TRAIN,
    PAPER_TRAIN_SEED,
    VehicleSpec,
    draw_paper_train,
    in_nominal_ranges,
    parse_vehicle_arg,
)
from kinofleet.errors import KinofleetError


def test_parse_vehicle_arg():
    spec = parse_vehicle_arg("heavy=3.0,0.75,1.6")
    assert spec == VehicleSpec("heavy", (3.0, 0.75, 1.6), "four_wheel")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("heavy", "NAME=ALPHA_M,MU_F,ALPHA_S"),
        ("heavy=1,2", "three numbers"),
        ("heavy=1,x,2", "three numbers"),
        ("heavy=nan,0.7,1", "alpha_m must be a finite positive number"),
        ("heavy=1,-0.7,1", "mu_f must be a finite positive number"),
        ("heavy=1,0.7,0", "alpha_s must be a finite positive number"),
        ("heavy=1,0.7,inf", "alpha_s must be a finite positive number"),
        ("bad/name=1,0.7,1", "invalid vehicle name"),
    ],
)
def test_bad_vehicle_args_are_one_line_errors(text, fragment):
    with pytest.raises(KinofleetError) as e:
        parse_vehicle_arg(text)
    assert fragment in str(e.value)
    assert "\n" not in str(e.value)


def test_out_of_range_configuration_is_allowed_for_simulation():
    spec = VehicleSpec.create("explorer", [5.0, 1.2, 0.3])
    assert not in_nominal_ranges(spec.configuration)


def test_unknown_embodiment_is_rejected():
    with pytest.raises(KinofleetError, match="unknown embodiment"):
        VehicleSpec.create("x", [1, 0.7, 1], embodiment="hovercraft")


def test_paper_train_is_the_seeded_draw_written_as_data():
    drawn = draw_paper_train(PAPER_TRAIN_SEED)
    assert [s.configuration for s in PAPER_TRAIN] == drawn
    assert len({s.name for s in PAPER_TRAIN}) == 8
    for spec in PAPER_TRAIN:
        assert in_nominal_ranges(spec.configuration)
    # the draw covers the box reasonably: each parameter spans at least half its range
    for i, (lo, hi) in enumerate(CONFIG_RANGES.values()):
        vals = [c[i] for c in drawn]
        assert max(vals) - min(vals) >= 0.5 * (hi - lo)


def test_paper_new_vehicles():
    assert [s.configuration for s in PAPER_NEW] == [(3.0, 0.75, 1.6), (0.6, 0.7, 0.8), (0.6, 0.75, 1.2)]
    assert all(math.isfinite(v) for s in PAPER_NEW for v in s.configuration)
