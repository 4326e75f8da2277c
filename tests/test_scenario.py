"""Scenarios: the shipped files match the paper's cases; seeded streams; clear config errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.config import ConfigError
from companion.vehicle import load_vehicle
from sim_bridge.scenario import PAPER_SCENARIOS, load_scenario, scenario_names, stable_stream_key

NOMINAL = load_vehicle("f450")


def test_shipped_scenarios_load_and_match_the_paper():
    names = scenario_names()
    for n in PAPER_SCENARIOS + ("hover", "step"):
        assert n in names
        s = load_scenario(n)
        assert s.name == n and s.physics_rate_hz == 1000.0 and s.control_rate_hz == 250.0
        assert s.integrator == "rk4" and s.physics_steps_per_control == 4
    nom = load_scenario("nominal")
    assert nom.parameter_variation == 0.0 and nom.wind["mean_speed_m_s"] == 0.0 and not nom.wind["gusts"]
    assert all(v == (0.0, 0.0, 0.0) for v in nom.noise.values())
    assert nom.plant_params(NOMINAL) is NOMINAL
    assert nom.duration_s == 100.0
    assert nom.trajectory["kind"] == "circle" and nom.trajectory["radius_m"] == 6.0
    assert nom.trajectory["period_s"] == 30.0 and nom.trajectory["climb_height_m"] == 5.0
    assert nom.trajectory["climb_time_s"] == 60.0
    assert nom.initial == {"pos_ned_m": (6.0, 0.0, 0.0), "yaw_rad": 0.0}
    for name, frac, wind in (("case_a", 0.05, 4.0), ("case_b", 0.10, 6.0), ("case_c", 0.15, 8.0)):
        s = load_scenario(name)
        assert s.parameter_variation == frac
        assert s.wind["mean_speed_m_s"] == wind and s.wind["gusts"]
        assert s.noise["gyro_variance_rad2_s2"] == (0.02, 0.02, 0.02)
        assert s.noise["position_variance_m2"] == (0.0, 0.0, 0.02)
        p = s.plant_params(NOMINAL)
        assert p.mass_kg == pytest.approx(1.4 * (1 + frac))
        assert p.thrust_coeff_n_s2 == pytest.approx(1.105e-5 * (1 - frac))
        assert p.inertia_kg_m2[2] == pytest.approx(3.66e-2 * (1 + frac))
        assert s.trajectory == nom.trajectory


def test_helpers_build_the_parts():
    s = load_scenario("case_c")
    plant = s.make_plant()
    assert plant.params.mass_kg == pytest.approx(1.4 * 1.15) and plant.dt_s == 0.001
    assert plant.state.on_ground and plant.state.pos_ned_m == (6.0, 0.0, 0.0)
    assert s.make_trajectory().sample(0.0).pos_ned_m == pytest.approx((6.0, 0.0, 0.0))
    assert s.make_wind().gust is not None and s.make_sensors().noisy
    assert s.with_duration(2.0).duration_s == 2.0 and s.duration_s == 100.0
    with pytest.raises(ValueError):
        s.with_duration(-1.0)


def test_rng_streams_independent_and_reproducible():
    s = load_scenario("case_a")
    a1, a2 = s.rng("wind").standard_normal(5), s.rng("wind").standard_normal(5)
    b = s.rng("sensors").standard_normal(5)
    assert np.array_equal(a1, a2) and not np.array_equal(a1, b)
    import dataclasses
    assert not np.array_equal(dataclasses.replace(s, seed=s.seed + 1).rng("wind").standard_normal(5), a1)
    # stable across processes (Python's hash() is salted per process; ours is not)
    code = ("from sim_bridge.scenario import load_scenario;"
            "print(repr(load_scenario('case_a').rng('wind').standard_normal(3).tolist()))")
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": str(k), "PATH": ""}, cwd=Path(__file__).parent.parent).stdout
            for k in (1, 2)}
    assert outs == {repr(a1[:3].tolist()) + "\n"}
    assert stable_stream_key("wind") == stable_stream_key("wind") != stable_stream_key("sensors")
    assert load_scenario("nominal").seed == s.seed   # on purpose: the cases differ by their disturbances only


def _open_loop_run(scenario, steps=1500):
    """Plant + wind + sensors as the runner wires them, with a fixed hover-ish command."""
    plant, wind, sensors = scenario.make_plant(), scenario.make_wind(), scenario.make_sensors()
    u = [1.1 * plant.params.hover_thrust_normalised] * 4
    airspeed, out = 0.0, []
    for k in range(steps):
        st = plant.state
        w = wind.sample(st.t_s, st.pos_ned_m, airspeed)
        st = plant.step(u, w)
        airspeed = sum((a - b) ** 2 for a, b in zip(st.vel_ned_m_s, w)) ** 0.5
        if k % 4 == 0:
            out.append((st, sensors.measure(st, plant.specific_force_frd_m_s2), w))
    return out


def test_same_seed_bit_identical_runs():
    s = load_scenario("case_c").with_duration(1.5)
    a, b = _open_loop_run(s), _open_loop_run(s)
    assert a == b
    import dataclasses
    c = _open_loop_run(dataclasses.replace(s, seed=s.seed + 1))
    assert c != a
    assert not a[-1][0].on_ground


def _write(tmp_path, text, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = yaml.safe_load((Path(__file__).parent.parent / "configs" / "scenarios" / "case_a.yaml").read_text())


@pytest.mark.parametrize("change, key, text", [
    ({"windd": {}}, "windd", "unknown key"),
    ({"wind": {"mean_speed": 4.0}}, "wind.mean_speed", "unknown key"),
    ({"seed": "abc"}, "seed", "integer"),
    ({"seed": 1.5}, "seed", "integer"),
    ({"seed": -1}, "seed", "out of range"),
    ({"duration_s": float("nan")}, "duration_s", "finite"),
    ({"duration_s": 0.0}, "duration_s", "out of range"),
    ({"parameter_variation": 0.9}, "parameter_variation", "[0.0, 0.5]"),
    ({"integrator": "rk45"}, "integrator", "'rk4'"),
    ({"control_rate_hz": 300.0}, "control_rate_hz", "whole number"),
    ({"control_rate_hz": 2000.0}, "control_rate_hz", "must not exceed"),
    ({"wind": {"gusts": 1}}, "wind.gusts", "true or false"),
    ({"noise": {"gyro_variance_rad2_s2": 0.02}}, "noise.gyro_variance_rad2_s2", "list"),
    ({"trajectory": {"kind": "circle", "radius_m": -6.0}}, "trajectory.radius_m", "out of range"),
    ({"trajectory": {"kind": "circle", "period_s": float("inf")}}, "trajectory.period_s", "finite"),
    ({"initial": {"pos_ned_m": [1, 2]}}, "initial.pos_ned_m", "3 elements"),
    ({"vehicle": "no_such_vehicle"}, "vehicle", "no such file"),
])
def test_config_errors_name_file_key_and_range(tmp_path, change, key, text):
    data = dict(BASE)
    data.update(change)
    p = _write(tmp_path, yaml.safe_dump(data))
    with pytest.raises(ConfigError) as ei:
        load_scenario(str(p))
    assert ei.value.key == key, str(ei.value)
    assert str(p) in str(ei.value) and text in str(ei.value)


def test_missing_seed_and_trajectory_are_errors(tmp_path):
    for drop in ("seed", "trajectory"):
        data = {k: v for k, v in BASE.items() if k != drop}
        p = _write(tmp_path, yaml.safe_dump(data), f"no_{drop}.yaml")
        with pytest.raises(ConfigError, match=f"{drop}: is required"):
            load_scenario(str(p))


def test_bad_vehicle_file_named_by_the_scenario(tmp_path):
    veh = yaml.safe_load((Path(__file__).parent.parent / "configs" / "vehicle" / "f450.yaml").read_text())
    veh["mass_kg"] = -1.4
    (tmp_path / "heavy.yaml").write_text(yaml.safe_dump(veh))
    data = dict(BASE, vehicle="heavy.yaml")
    p = _write(tmp_path, yaml.safe_dump(data))
    with pytest.raises(ConfigError) as ei:
        load_scenario(str(p))
    assert ei.value.key == "mass_kg" and "heavy.yaml" in str(ei.value) and "out of range" in str(ei.value)
    veh["mass_kg"] = 1.4
    (tmp_path / "heavy.yaml").write_text(yaml.safe_dump(veh))
    s = load_scenario(str(p))    # a relative vehicle path is relative to the scenario file
    assert s.nominal_vehicle().mass_kg == 1.4


def test_initial_in_the_air_and_defaults(tmp_path):
    data = dict(BASE, initial={"pos_ned_m": [0.0, 0.0, -5.0], "yaw_rad": 0.5})
    s = load_scenario(str(_write(tmp_path, yaml.safe_dump(data), "air.yaml")))
    plant = s.make_plant()
    assert not plant.state.on_ground and plant.state.euler_rad == (0.0, 0.0, 0.5)
    assert plant.state.rotor_speeds_rad_s[0] == pytest.approx(plant.params.hover_rotor_speed_rad_s)
    minimal = {"seed": 3, "trajectory": {"kind": "hover", "position_ned_m": [1.0, 2.0, -2.0]}}
    s = load_scenario(str(_write(tmp_path, yaml.safe_dump(minimal), "minimal.yaml")))
    assert s.name == "minimal" and s.duration_s == 30.0 and s.initial["pos_ned_m"] == (1.0, 2.0, 0.0)
    assert s.vehicle == "f450" and s.physics_rate_hz == 1000.0
