"""companion.autopilot_fit: PX4's parameters against the vehicle the companion's model is of.

PX4's own parameters (SITL extsim airframe 10016, iris) are refused, naming the misfits; the
shipped F450 files, the emulated PX4's defaults and geometries that differ from the F450's only
in scale (SIH's, airframe 4001's) are accepted; each rule, broken once, gives its finding.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from companion.autopilot_fit import REFUSE, WARN, allocation_effect, check_autopilot_params, params_needed
from companion.control.cascaded_pid import Px4Gains
from companion.px4params import read_qgc_params
from companion.vehicle import load_vehicle

REPO = Path(__file__).resolve().parents[1]
F450 = load_vehicle("f450")
TILT_DEG = 35.0                     # configs/gains/default.yaml limits.tilt_max_deg
MODES = ("attitude", "rates", "actuators")


def _px4_defaults() -> dict[str, float]:
    """PX4 v1.15's defaults of the parameters the check reads (the control modules' defaults are
    Px4Gains'; CA_ROTORn_CT 6.5, MPC_THR_HOVER 0.5, MPC_TILTMAX_AIR 45)."""
    g = Px4Gains()
    d = {f.name.upper(): float(getattr(g, f.name)) for f in fields(g) if getattr(g, f.name) is not None}
    d.update({"MPC_THR_HOVER": 0.5, "MPC_TILTMAX_AIR": 45.0, "CA_AIRFRAME": 0.0, "CA_ROTOR_COUNT": 4.0})
    for i in range(4):
        d[f"CA_ROTOR{i}_CT"] = 6.5
    return d


def _airframe(geometry) -> dict[str, float]:
    d = _px4_defaults()
    for i, (px, py, km) in enumerate(geometry):
        d.update({f"CA_ROTOR{i}_PX": px, f"CA_ROTOR{i}_PY": py, f"CA_ROTOR{i}_KM": km})
    return d


#: PX4 v1.15.3 SITL extsim as it starts (ROMFS init.d-posix/airframes/10016_none_iris: the iris
#: rotor geometry, the rest PX4's defaults); tests/test_px4_params.py checks it against the real PX4
PX4_IRIS = _airframe(((0.1515, 0.245, 0.05), (-0.1515, -0.1875, 0.05), (0.1515, -0.245, -0.05),
                      (-0.1515, 0.1875, -0.05)))
#: airframe 4001 (generic quad X; what firmware_params/px4_pixhawk6x_f450_offboard_telem2.params
#: selects) and 10040 (SIH quad X): rotors at ±1 m, KM ±0.05 (PX4's defaults)
PX4_QUAD_X = _airframe(((1.0, 1.0, 0.05), (-1.0, -1.0, 0.05), (1.0, -1.0, -0.05), (-1.0, 1.0, -0.05)))


def _with_file(base: dict, name: str) -> dict:
    d = dict(base)
    d.update({r.name: float(r.value) for r in read_qgc_params(REPO / "firmware_params" / name)})
    return d


def _check(params, mode="rates"):
    return check_autopilot_params(params, F450, mode, TILT_DEG)


@pytest.mark.parametrize("mode", ["attitude", "rates"])
def test_px4s_own_iris_parameters_are_refused_naming_the_misfits(mode):
    found = _check(PX4_IRIS, mode)
    assert all(f.action == REFUSE for f in found), [f.text() for f in found]
    names = {n for f in found for n in f.names}
    # the hover thrust (0.5 against the F450's m g / T_max = 0.311) and every rotor position
    # (the iris: front rotors 0.245 m out, rear 0.1875 m, 0.1515 m fore/aft; the F450: 0.159 m)
    assert names == {"MPC_THR_HOVER"} | {f"CA_ROTOR{i}_{k}" for i in range(4) for k in ("PX", "PY")}, names
    # KM 0.05 and CT 6.5 differ from the F450's only in scale, which PX4's allocation
    # normalises away: not named; the rate gains are PX4's defaults either way
    alloc = next(f for f in found if "CA_ROTOR0_PX" in f.names)
    assert "roll x0.70" in alloc.expected and "yaw x0.88" in alloc.expected
    assert "a yaw command moves roll by +0.17" in alloc.expected


def test_the_allocation_effect_of_the_iris_geometry_on_the_f450():
    """What the message quotes, from PX4's allocator math (px4_loops.px4_allocation_mix): the
    iris's mix gives the F450 0.70 of the roll torque, 0.88 of the yaw torque the model expects,
    and each unit of yaw command 0.17 of roll; pitch and thrust are untouched."""
    G = allocation_effect(PX4_IRIS, F450)
    assert G[0, 0] == pytest.approx(0.701, abs=5e-3)
    assert G[2, 2] == pytest.approx(0.883, abs=5e-3)
    assert G[0, 2] == pytest.approx(0.166, abs=5e-3)
    assert G[1, 1] == pytest.approx(1.0, abs=1e-9) and G[3, 3] == pytest.approx(1.0, abs=1e-9)
    # the F450's own geometry in any common scale is the identity
    assert np.allclose(allocation_effect(PX4_QUAD_X, F450), np.eye(4), atol=1e-9)


@pytest.mark.parametrize("base,files", [
    (PX4_IRIS, ["px4_sitl_f450.params"]),                       # SITL extsim + the F450 file
    (PX4_IRIS, ["px4_pixhawk6x_f450_hitl.params"]),             # the HITL file sets all of it
    (PX4_QUAD_X, ["px4_pixhawk6x_f450_offboard_telem2.params", "px4_pixhawk6x_f450_rig_fsi6.params"]),
])
@pytest.mark.parametrize("mode", MODES)
def test_the_shipped_f450_parameter_files_fit(base, files, mode):
    p = base
    for f in files:
        p = _with_file(p, f)
    assert _check(p, mode) == []


@pytest.mark.parametrize("mode", MODES)
def test_the_emulated_px4s_defaults_fit(mode):
    from sim_bridge.params import ParamStore, px4_definitions

    store = ParamStore(px4_definitions(F450))
    assert _check({n: store.get(n) for n in params_needed(mode)}, mode) == []


def test_a_geometry_that_differs_only_in_scale_fits():
    p = dict(_with_file(PX4_IRIS, "px4_sitl_f450.params"))
    for i in range(4):
        for k in ("PX", "PY"):
            p[f"CA_ROTOR{i}_{k}"] *= 1.414          # arm l instead of l/sqrt(2)
        p[f"CA_ROTOR{i}_KM"] *= 0.5
        p[f"CA_ROTOR{i}_CT"] = 1.0
    assert _check(p) == []


F450_PX4 = _with_file(PX4_IRIS, "px4_sitl_f450.params")


# (changes, mode, action of the finding, the parameters it names)
BREAKS = [
    ({"CA_AIRFRAME": 1}, "rates", REFUSE, {"CA_AIRFRAME"}),
    ({"CA_ROTOR_COUNT": 6}, "rates", REFUSE, {"CA_ROTOR_COUNT"}),
    ({"CA_ROTOR2_KM": 0.073}, "rates", REFUSE, {"CA_ROTOR2_KM"}),          # a rotor's spin reversed
    ({"CA_ROTOR0_PX": 0.21}, "rates", REFUSE, {"CA_ROTOR0_PX"}),           # one rotor 5 cm forward
    ({"CA_ROTOR1_CT": 8.0}, "attitude", REFUSE, {"CA_ROTOR1_CT"}),         # one rotor weaker than the rest
    ({"MC_ROLLRATE_P": 0.18}, "rates", REFUSE, {"MC_ROLLRATE_P", "MC_ROLLRATE_K"}),   # +20 %
    ({"MC_PITCHRATE_K": 0.8}, "rates", REFUSE, {"MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D",
                                                  "MC_PITCHRATE_K"}),
    ({"MC_YAWRATE_I": 0.2}, "attitude", REFUSE, {"MC_YAWRATE_I", "MC_YAWRATE_K"}),
    ({"MC_ROLLRATE_D": 0.006}, "rates", REFUSE, {"MC_ROLLRATE_D", "MC_ROLLRATE_K"}),
    ({"MC_YAWRATE_D": 0.001}, "rates", REFUSE, {"MC_YAWRATE_D", "MC_YAWRATE_K"}),   # the model's is 0
    ({"MC_ROLLRATE_FF": 0.05}, "rates", REFUSE, {"MC_ROLLRATE_FF"}),
    ({"MC_RR_INT_LIM": 0.5}, "rates", WARN, {"MC_RR_INT_LIM"}),
    ({"IMU_GYRO_CUTOFF": 80.0}, "rates", WARN, {"IMU_GYRO_CUTOFF"}),
    ({"IMU_DGYRO_CUTOFF": 20.0}, "attitude", WARN, {"IMU_DGYRO_CUTOFF"}),
    ({"MC_AIRMODE": 1}, "rates", WARN, {"MC_AIRMODE"}),
    ({"MPC_THR_HOVER": 0.45}, "actuators", REFUSE, {"MPC_THR_HOVER"}),
    ({"MPC_THR_HOVER": 0.2}, "rates", REFUSE, {"MPC_THR_HOVER"}),
    ({"MPC_TILTMAX_AIR": 30.0}, "rates", WARN, {"MPC_TILTMAX_AIR"}),
    ({"MC_ROLL_P": 9.0}, "attitude", REFUSE, {"MC_ROLL_P"}),
    ({"MC_YAW_WEIGHT": 0.8}, "attitude", REFUSE, {"MC_YAW_WEIGHT"}),
    ({"MC_PITCHRATE_MAX": 150.0}, "attitude", REFUSE, {"MC_PITCHRATE_MAX"}),
    ({"MC_YAWRATE_MAX": 400.0}, "attitude", WARN, {"MC_YAWRATE_MAX"}),
    ({"MC_ROLLRATE_P": None}, "rates", REFUSE, {"MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D",
                                                 "MC_ROLLRATE_FF", "MC_ROLLRATE_K"}),   # not readable
    ({"CA_ROTOR3_PY": None}, "rates", REFUSE, {"CA_ROTOR3_PY"}),
    ({"MPC_THR_HOVER": None}, "actuators", REFUSE, {"MPC_THR_HOVER"}),
]


@pytest.mark.parametrize("changes,mode,action,names", BREAKS)
def test_each_rule_broken_once_gives_its_finding(changes, mode, action, names):
    p = dict(F450_PX4)
    p.update(changes)
    found = _check(p, mode)
    # one finding (K, which scales P, I and D alike: one for each)
    assert len(found) == (3 if any(n.endswith("RATE_K") for n in changes) else 1), [f.text() for f in found]
    assert {f.action for f in found} == {action}
    assert {n for f in found for n in f.names} == names, [f.text() for f in found]
    for n in changes:
        assert all(n in f.text() for f in found)


# within the bounds: no finding (the bounds are not "anything but the default")
WITHIN = [
    ({"MC_ROLLRATE_P": 0.16}, "rates"),                 # +6.7 %
    ({"MC_PITCHRATE_K": 1.05, "MC_PITCHRATE_P": 0.145}, "rates"),
    ({"MPC_THR_HOVER": 0.40}, "rates"),                 # inside 0.230..0.420
    ({"MPC_TILTMAX_AIR": 35.0}, "rates"),
    ({"MC_ROLL_P": 9.0, "MC_ROLLRATE_MAX": 150.0}, "rates"),    # PX4's attitude loop: not in rates mode
    ({"MC_ROLLRATE_P": 0.5, "CA_ROTOR0_PX": 0.3}, "actuators"),  # nor PX4's rate loop and allocator
    ({"MC_YAWRATE_D": 1e-4}, "rates"),
]


@pytest.mark.parametrize("changes,mode", WITHIN)
def test_within_the_bounds_nothing_is_found(changes, mode):
    p = dict(F450_PX4)
    p.update(changes)
    assert _check(p, mode) == []


def test_the_tilt_rule_needs_the_controllers_limit():
    p = dict(F450_PX4, MPC_TILTMAX_AIR=20.0)
    assert check_autopilot_params(p, F450, "rates", None) == []


def test_the_hover_bound_follows_the_vehicle_file():
    # a 15 % heavier F450 file hovers at 0.357: PX4's 0.31 is still within Case C's variation of
    # it; a 60 % heavier one (0.497) makes PX4's 0.31 the misfit
    import dataclasses

    heavy = dataclasses.replace(F450, mass_kg=F450.mass_kg * 1.6)
    assert check_autopilot_params(F450_PX4, dataclasses.replace(F450, mass_kg=F450.mass_kg * 1.15), "rates",
                                  TILT_DEG) == []
    found = check_autopilot_params(F450_PX4, heavy, "rates", TILT_DEG)
    assert [f.names for f in found] == [("MPC_THR_HOVER",)]
    assert check_autopilot_params(PX4_IRIS | {f"CA_ROTOR{i}_{k}": F450_PX4[f"CA_ROTOR{i}_{k}"] for i in range(4)
                                              for k in ("PX", "PY")}, heavy, "rates", TILT_DEG) == []


def test_what_is_read_per_mode():
    assert [len(params_needed(m)) for m in MODES] == [48, 41, 2]


@pytest.mark.parametrize("hover,fits", [(0.231, True), (0.229, False), (0.419, True), (0.422, False)])
def test_the_hover_thrust_bound_is_case_cs_variation_of_the_f450s(hover, fits):
    # m g / T_max = 0.3106; (1 + 0.15) / (1 - 0.15) = 1.353 either way: 0.2296..0.4203
    assert (_check(dict(F450_PX4, MPC_THR_HOVER=hover)) == []) is fits


@pytest.mark.parametrize("mode", ["thrust_torque", "motors"])
def test_the_torque_path_is_refused_an_offboard_loss_time_px4_would_fly_open_loop_through(mode):
    """On the torque path PX4 holds the last motor outputs until its offboard-loss failsafe:
    COM_OF_LOSS_T above TORQUE_PATH_MAX_OF_LOSS_S (0.2 s) is refused, naming it; the shipped
    DDS files' 0.2 s passes; not readable is refused; rates does not read it."""
    from companion.autopilot_fit import TORQUE_PATH_MAX_OF_LOSS_S

    assert "COM_OF_LOSS_T" in params_needed(mode) and "COM_OF_LOSS_T" not in params_needed("rates")
    base = _with_file(PX4_QUAD_X, "px4_pixhawk6x_f450_offboard_telem2.params")      # COM_OF_LOSS_T 0.5
    assert base["COM_OF_LOSS_T"] == 0.5
    found = [f for f in _check(base, mode) if "COM_OF_LOSS_T" in f.names]
    assert len(found) == 1 and found[0].action == REFUSE and found[0].values == (0.5,), [f.text() for f in found]
    assert "open-loop" in found[0].why and f"<= {TORQUE_PATH_MAX_OF_LOSS_S:g} s" in found[0].expected
    for name in ("px4_pixhawk6x_f450_uxrce_dds.params", "px4_pixhawk6x_f450_uxrce_dds_telem3.params"):
        shipped = _with_file(base, name)
        assert shipped["COM_OF_LOSS_T"] == pytest.approx(TORQUE_PATH_MAX_OF_LOSS_S)
        assert not [f for f in _check(shipped, mode) if "COM_OF_LOSS_T" in f.names], name
    unread = dict(base)
    del unread["COM_OF_LOSS_T"]
    found = [f for f in _check(unread, mode) if "COM_OF_LOSS_T" in f.names]
    assert len(found) == 1 and found[0].action == REFUSE and found[0].values == (None,)
