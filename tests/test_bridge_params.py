"""sim_bridge.params: PX4 parameter store, wire encoding, QGC .params files, persistence."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest

from companion.config import ConfigError
from companion.vehicle import load_vehicle
from sim_bridge.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamStore,
    decode_wire,
    encode_wire,
    px4_definitions,
)

REPO = Path(__file__).resolve().parents[1]


def store(path=None):
    return ParamStore(px4_definitions(load_vehicle("f450")), path=path)


def test_px4_defaults_and_vehicle_values():
    s = store()
    assert s["COM_OF_LOSS_T"] == 1.0 and s["COM_OBL_RC_ACT"] == 0 and s["MAV_FWDEXTSP"] == 1
    assert s["COM_DISARM_LAND"] == 2.0 and s["MIS_TAKEOFF_ALT"] == 2.5 and s["MPC_LAND_SPEED"] == 0.7
    v = load_vehicle("f450")
    assert s["MPC_THR_HOVER"] == pytest.approx(v.hover_thrust_normalised)
    assert s["SIH_MASS"] == v.mass_kg and s["SIH_IZZ"] == v.inertia_kg_m2[2]
    assert all(len(d.name) <= 16 for d in s.defs)


def test_int32_bytewise_encoding_as_px4():
    f = encode_wire(921600, MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", f) == struct.pack("<i", 921600)
    assert decode_wire(f, MAV_PARAM_TYPE_INT32) == 921600
    assert decode_wire(encode_wire(-1, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32) == -1
    assert encode_wire(0.5, MAV_PARAM_TYPE_REAL32) == 0.5


@pytest.mark.parametrize("name,value,ptype,why", [
    ("NOPE", 1.0, None, "unknown"),
    ("COM_OF_LOSS_T", 1.0, MAV_PARAM_TYPE_INT32, "REAL32"),
    ("COM_OBL_RC_ACT", 2.5, None, "INT32"),
    ("COM_OF_LOSS_T", 61.0, None, "out of range"),
    ("COM_OF_LOSS_T", math.inf, None, "finite"),
    ("COM_OBL_RC_ACT", 8, None, "out of range"),
    ("SIH_MASS", 2.0, None, "read-only"),
])
def test_refused_changes_say_why(name, value, ptype, why):
    s = store()
    with pytest.raises(ParamError, match=why):
        s.set(name, value, ptype)


def test_values_stored_as_float32_and_persisted(tmp_path):
    p = tmp_path / "p.params"
    s = store(p)
    assert s.set("COM_OF_LOSS_T", 0.3) == struct.unpack("<f", struct.pack("<f", 0.3))[0]
    s.set("COM_OBL_RC_ACT", 4)
    text = p.read_text()
    assert "1\t1\tCOM_OBL_RC_ACT\t4\t6" in text and "# Vehicle-Id Component-Id Name Value Type" in text
    s2 = store(p)
    assert s2["COM_OBL_RC_ACT"] == 4 and s2["COM_OF_LOSS_T"] == s["COM_OF_LOSS_T"]


def test_firmware_parameter_files_load_completely():
    for f in ("px4_pixhawk6x_f450_offboard_telem2.params", "px4_pixhawk6x_f450_hitl.params"):
        s = store()
        unknown = s.load_qgc(REPO / "firmware_params" / f, persist=False)
        assert unknown == [], f
        assert s["SER_TEL2_BAUD"] == 921600 and s["MAV_1_CONFIG"] == 102 and s["MAV_1_MODE"] == 2
    assert s["SYS_HITL"] == 1 and s["SYS_AUTOSTART"] == 1001


def test_qgc_file_errors_name_file_and_line(tmp_path):
    s = store()
    bad = tmp_path / "bad.params"
    bad.write_text("# header\n1\t1\tCOM_OF_LOSS_T\t1.0\n")
    with pytest.raises(ConfigError, match="line 2.*5 tab-separated"):
        s.load_qgc(bad)
    bad.write_text("1\t1\tCOM_OF_LOSS_T\t99\t9\n")
    with pytest.raises(ConfigError, match="line 1.*out of range"):
        s.load_qgc(bad)
    bad.write_text("1\t1\tCOM_OBL_RC_ACT\t1\t9\n")
    with pytest.raises(ConfigError, match="INT32"):
        s.load_qgc(bad)
    assert s["COM_OF_LOSS_T"] == 1.0          # nothing applied from a bad file
    ok = tmp_path / "ok.params"
    ok.write_text("1\t1\tCOM_OF_LOSS_T\t0.8\t9\n1\t1\tSOME_OTHER_PARAM\t3\t6\n")
    assert s.load_qgc(ok, persist=False) == ["SOME_OTHER_PARAM"]
    assert s["COM_OF_LOSS_T"] == pytest.approx(0.8)


def test_inner_loop_parameters_reach_the_emulated_px4_at_start_and_on_change():
    """MC_*/IMU_*/THR_MDL_FAC configure the emulated loops: a loaded file's values at start,
    a PARAM_SET later (the same file configures PX4 and the emulation)."""
    from companion.vehicle import load_vehicle
    from sim_bridge.bridge.autopilot import EmulatedPx4
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    v = load_vehicle("f450")
    s = store()
    s.load_qgc(REPO / "firmware_params" / "px4_pixhawk6x_f450_offboard_telem2.params", persist=False)
    sim = SimulatedVehicle(load_scenario("hover"), v)
    assert sim.inner.gains.thr_mdl_fac == 0.0
    ap = EmulatedPx4(sim, s)
    assert sim.inner.gains.thr_mdl_fac == pytest.approx(1.0)          # the file's, at start
    assert sim.inner.allocator.thr_mdl_fac == pytest.approx(1.0)
    s.set("MC_ROLLRATE_P", 0.2)
    assert sim.inner.gains.mc_rollrate_p == pytest.approx(0.2)         # a change, as it happens
    untouched = SimulatedVehicle(load_scenario("hover"), v)
    EmulatedPx4(untouched, store())                                      # PX4's defaults: no change
    assert untouched.inner.gains == SimulatedVehicle(load_scenario("hover"), v).inner.gains
    del ap
