"""The adoption rule of ``sim-bridge tune --validate-px4`` (sim_bridge/tuning/validate.py) on
px4-matrix results made here (no PX4), and the space file's validate: section checks."""

from __future__ import annotations

import textwrap

import pytest

from companion.config import ConfigError
from sim_bridge.px4_matrix import Cell, CellResult, summarize
from sim_bridge.tuning.space import load_space
from sim_bridge.tuning.validate import decide

SCENARIOS, FLIGHTS, SEEDS = ("case_b", "case_c"), ("rates",), (4001, 4002)
MSE = {"x": 1e-2, "y": 1e-2, "z": 1e-3, "phi": 1e-4, "theta": 1e-4, "psi": 1e-3}


def cell(scenario, seed, flight="rates", trips=None, error=None, scored=True):
    return CellResult(Cell(scenario, seed, flight), 0 if error is None else 1, 60.0,
                      mse_true=dict(MSE) if scored else {}, safety_trips=trips or {}, error=error)


def clean():
    return [cell(sc, s) for sc in SCENARIOS for s in SEEDS]


def test_a_clean_validation_adopts():
    d = decide(summarize(clean()), SCENARIOS, FLIGHTS, SEEDS)
    assert d.adopted and d.reasons == ()


def test_one_tilt_trip_in_one_flight_rejects_and_names_it():
    cells = clean()
    cells[3] = cell("case_c", 4002, trips={"tilt": 1})
    d = decide(summarize(cells), SCENARIOS, FLIGHTS, SEEDS)
    assert not d.adopted
    assert d.reasons == ("case_c rates: 1 safety trip(s) (seed 4002: tilt 1)",)


def test_a_failed_or_unscored_session_rejects():
    # a session that did not fly proves nothing about trips
    cells = clean()
    cells[0] = cell("case_b", 4001, error="px4-session exit 1: EKF never aligned", scored=False)
    d = decide(summarize(cells), SCENARIOS, FLIGHTS, SEEDS)
    assert not d.adopted
    assert any("case_b rates: 1 of 2 session(s) failed (seeds 4001)" == r for r in d.reasons)
    assert any("case_b rates: 1 of 2 seed(s) scored" == r for r in d.reasons)


def test_a_missing_row_rejects():
    cells = [c for c in clean() if c.cell.scenario == "case_b"]
    d = decide(summarize(cells), SCENARIOS, FLIGHTS, SEEDS)
    assert not d.adopted and d.reasons == ("case_c rates: not flown",)


def _space(tmp_path, validate: str):
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent("""\
        name: s
        base: default
        parameters:
          - {gain: attitude_px4_modes.k_p, axes: [roll, pitch], low: 2.0, high: 9.0}
        flights: {scenarios: [case_c], seeds: [3001, 3002], output_mode: rates}
        """) + validate)
    return load_space(p)


def test_the_shipped_px4_modes_space_validates_on_unseen_seeds():
    s = load_space("px4_modes")
    assert s.output_mode == "rates" and s.link_delay_cycles == 5
    assert not set(s.validate["seeds"]) & set(s.seeds)
    assert {q.section for q in s.params} == {"position_px4_modes", "attitude_px4_modes"}


@pytest.mark.parametrize("text, match", [
    # a training seed in the validation
    ("validate: {seeds: [4001, 3002]}\n", r"validate\.seeds\[1\].*3002 is a training seed"),
    # a validation flight other than the companion's modes
    ("validate: {flights: [px4-position]}\n", r"validate\.flights\[0\].*'px4-position'"),
    # the validation sets the gains itself
    ("validate: {session_args: [--gains, x.yaml]}\n", r"validate\.session_args\[0\].*--gains"),
])
def test_a_bad_validation_section_is_refused_naming_the_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        _space(tmp_path, text)


def test_the_comparison_in_other_modes_names_modes_other_than_the_flights(tmp_path):
    with pytest.raises(ConfigError, match=r"compare\.other_output_modes\[0\].*'rates'"):
        _space(tmp_path, "compare: {other_output_modes: [rates]}\n")
    assert load_space("px4_modes").compare["other_output_modes"] == ["attitude"]
