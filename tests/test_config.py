import math

import pytest

from companion.config import ConfigError
from companion.vehicle import load_vehicle


def write(tmp_path, text):
    p = tmp_path / "v.yaml"
    p.write_text(text)
    return p


BASE = """mass_kg: 1.4
inertia_kg_m2: [2.11e-2, 2.19e-2, 3.66e-2]
rotor_inertia_kg_m2: 1.28e-4
thrust_coeff_n_s2: 1.105e-5
torque_to_thrust_m: 7.3e-2
arm_length_m: 0.225
"""


def test_f450_loads_with_table1_values():
    v = load_vehicle("f450")
    assert v.mass_kg == 1.4 and v.inertia_kg_m2 == (2.11e-2, 2.19e-2, 3.66e-2)
    assert math.isclose(v.hover_rotor_speed_rad_s, math.sqrt(1.4 * 9.80665 / (4 * 1.105e-5)))


@pytest.mark.parametrize(
    "text, key, words",
    [
        (BASE + "bogus: 1\n", "bogus", "unknown key"),
        (BASE.replace("mass_kg: 1.4", "mass_kg: -1"), "mass_kg", "out of range"),
        (BASE.replace("mass_kg: 1.4", "mass_kg: heavy"), "mass_kg", "must be a number"),
        (BASE.replace("mass_kg: 1.4", "mass_kg: .nan"), "mass_kg", "finite"),
        (BASE.replace("[2.11e-2, 2.19e-2, 3.66e-2]", "[2.11e-2, 2.19e-2]"), "inertia_kg_m2", "3 elements"),
        (BASE.replace("mass_kg: 1.4\n", ""), "mass_kg", "required"),
        (BASE + "rotor_speed_max_rad_s: 300\n", "rotor_speed_max_rad_s", "cannot lift"),
        (BASE + "rotor_speed_max_rad_s: .inf\n", "rotor_speed_max_rad_s", "finite"),
    ],
)
def test_bad_vehicle_files_name_file_and_key(tmp_path, text, key, words):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_vehicle(p)
    msg = str(exc.value)
    assert str(p) in msg and key in msg and words in msg


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_vehicle(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_vehicle(write(tmp_path, "mass_kg: [1,\n"))


def test_perturbed_is_adverse():
    v = load_vehicle("f450")
    c = v.perturbed(0.15)
    assert c.mass_kg > v.mass_kg and c.inertia_kg_m2[2] > v.inertia_kg_m2[2]
    assert c.thrust_coeff_n_s2 < v.thrust_coeff_n_s2
