"""The companion's pure parts: telemetry decoding, setpoint encoding, safety, config, CSV log."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.app.safety import SafetyMonitor
from companion.app.settings import load_settings
from companion.app.setpoints import MASK_ATTITUDE, MASK_RATES, encode_setpoint, setpoint_is_finite
from companion.app.signals import SignalLog, export_csv, read_signals
from companion.app.telemetry import Firmware, Telemetry, firmware_from_autopilot_version, px4_mode_name
from companion.config import ConfigError
from companion.messages import ActuatorTarget, AttitudeTarget, ControlOutput, Measurement, RatesTarget, StateEstimate

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def _mav(src=1):
    return mavlink2.MAVLink(None, srcSystem=src, srcComponent=1)


def _decoded(msg, src=1):
    """Pack and parse, as the link does: the message the companion really sees."""
    mav = _mav(src)
    buf = msg.pack(mav)
    return mavlink2.MAVLink(None).parse_char(buf)


def test_px4_modes_decode_as_px4_encodes_them():
    assert px4_mode_name(6 << 16) == "OFFBOARD"
    assert px4_mode_name((4 << 16) | (3 << 24)) == "AUTO_LOITER"
    assert px4_mode_name(3 << 16) == "POSCTL"


def test_telemetry_freshest_sample_and_odd_messages_are_counted_not_raised():
    mav = _mav()
    t = Telemetry()
    hb = _decoded(mav.heartbeat_encode(2, 12, 1 | 128, 6 << 16, 4))
    assert t.handle(hb, 0.0) == "HEARTBEAT" and t.armed and t.offboard and t.target_system == 1
    assert t.handle(_decoded(mav.attitude_encode(100, 0.1, 0.2, 0.3, 0, 0, 0)), 0.01) == "ATTITUDE"
    # a reordered (older) sample does not replace the fresh one
    assert t.handle(_decoded(mav.attitude_encode(96, 9.0, 9.0, 9.0, 0, 0, 0)), 0.02) is None
    assert t.attitude.value[0] == pytest.approx(0.1) and t.rejected["stale_ATTITUDE"] == 1
    # non-finite values are refused
    assert t.handle(_decoded(mav.attitude_encode(104, float("nan"), 0, 0, 0, 0, 0)), 0.03) is None
    assert t.rejected["nonfinite_ATTITUDE"] == 1
    # another system's data is ignored
    other = _decoded(_mav(7).attitude_encode(200, 1, 1, 1, 0, 0, 0), src=7)
    assert t.handle(other, 0.04) is None and t.rejected["other_system"] == 1
    # a GCS heartbeat is not the autopilot
    gcs = _decoded(mav.heartbeat_encode(6, 8, 0, 0, 4), src=255)
    assert t.handle(gcs, 0.05) is None
    # garbage objects are counted
    assert t.handle(object(), 0.06) is None and t.rejected["not_a_message"] == 1


def test_telemetry_measurement_is_the_dataclass_of_the_freshest_samples():
    """Telemetry.measurement builds the frozen Measurement without its __init__: every field, equal."""
    mav = _mav()
    t = Telemetry()
    t.handle(_decoded(mav.heartbeat_encode(2, 12, 129, 6 << 16, 4)), 0.0)
    t.handle(_decoded(mav.attitude_encode(100, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)), 0.01)
    t.handle(_decoded(mav.highres_imu_encode(100_000, 1, 2, 3, 4, 5, 6, 0, 0, 0, 0, 0, 0, 0, 0)), 0.01)
    t.handle(_decoded(mav.local_position_ned_encode(100, 7, 8, 9, 10, 11, 12)), 0.01)
    a, g, p = t.attitude.value, t.imu.value, t.position.value
    m = t.measurement()
    assert m == Measurement(t_s=0.1, euler_rad=a[:3], gyro_frd_rad_s=g[:3], pos_ned_m=p[:3], vel_ned_m_s=p[3:],
                            accel_frd_m_s2=g[3:])
    assert vars(m).keys() == {f.name for f in dataclasses.fields(Measurement)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.t_s = 1.0


def test_mode_change_is_recorded():
    mav = _mav()
    t = Telemetry()
    t.handle(_decoded(mav.heartbeat_encode(2, 12, 129, 6 << 16, 4)), 0.0)
    t.handle(_decoded(mav.heartbeat_encode(2, 12, 129, 3 << 16, 4)), 1.0)
    assert t.mode_changes == [(1.0, 6 << 16, 3 << 16)] and not t.offboard


def _version(flight_sw, custom=b"\0" * 8, caps=64, middleware=b"\0" * 8):
    mav = _mav()
    return _decoded(mav.autopilot_version_encode(caps, flight_sw, 0, 0, 0, list(custom), list(middleware),
                                                 [0] * 8, 0, 0, 0))


def test_actuator_mode_is_refused_on_stock_px4_and_accepted_on_the_bridge():
    from sim_bridge.bridge.px4_defs import BRIDGE_CUSTOM_VERSION, LOCKSTEP_CUSTOM_VERSION

    from companion.app.flight import BRIDGE_MARKERS

    v115 = (1 << 24) | (15 << 16) | (2 << 8) | 255
    stock = firmware_from_autopilot_version(_version(v115, caps=64 | 256), BRIDGE_MARKERS)
    ok, why = stock.accepts_actuator_setpoints()
    assert stock.text == "PX4 1.15.2" and not ok and "1.14" in why
    bridge = firmware_from_autopilot_version(_version(v115, BRIDGE_CUSTOM_VERSION), BRIDGE_MARKERS)
    assert bridge.is_hil_bridge and bridge.accepts_actuator_setpoints()[0] and not bridge.lockstep
    locked = firmware_from_autopilot_version(_version(v115, BRIDGE_CUSTOM_VERSION, middleware=LOCKSTEP_CUSTOM_VERSION),
                                             BRIDGE_MARKERS)
    assert locked.is_hil_bridge and locked.lockstep and "lockstep" in locked.text
    # only the bridge's own marker counts: stock PX4's middleware version is a git hash
    assert not firmware_from_autopilot_version(_version(v115, middleware=LOCKSTEP_CUSTOM_VERSION),
                                               BRIDGE_MARKERS).lockstep
    v113 = (1 << 24) | (13 << 16) | (3 << 8) | 255
    old = firmware_from_autopilot_version(_version(v113, caps=256), BRIDGE_MARKERS)
    assert old.accepts_actuator_setpoints()[0]
    old_nocap = firmware_from_autopilot_version(_version(v113, caps=64), BRIDGE_MARKERS)
    assert not old_nocap.accepts_actuator_setpoints()[0]


def test_setpoints_encode_with_px4_type_mask_semantics():
    mav = _mav()
    m = _decoded(encode_setpoint(mav, AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.5), 1234, 1, 1))
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == MASK_ATTITUDE
    assert not m.type_mask & 128 and m.thrust == pytest.approx(0.5) and m.time_boot_ms == 1234
    m = _decoded(encode_setpoint(mav, AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.5, 0.2), 0, 1, 1))
    assert not m.type_mask & 4 and m.body_yaw_rate == pytest.approx(0.2)
    m = _decoded(encode_setpoint(mav, RatesTarget((0.1, -0.2, 0.3), 1.7), 0, 1, 1))
    assert m.type_mask == MASK_RATES and not m.type_mask & 7
    assert (m.body_roll_rate, m.body_pitch_rate) == pytest.approx((0.1, -0.2)) and m.thrust == 1.0  # clipped
    m = _decoded(encode_setpoint(mav, ActuatorTarget((0.1, -2.0, 0.0), 0.4), 10, 1, 1))
    assert m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and m.group_mlx == 0
    assert list(m.controls[:4]) == pytest.approx([0.1, -1.0, 0.0, 0.4])
    assert not setpoint_is_finite(RatesTarget((math.nan, 0.0, 0.0), 0.5))


def _meas(pos=(0.0, 0.0, -2.0), euler=(0.0, 0.0, 0.0)):
    return Measurement(0.0, euler, (0.0, 0.0, 0.0), pos, (0.0, 0.0, 0.0))


def test_safety_checks_trip_on_each_limit():
    cfg = load_settings()["safety"]
    s = SafetyMonitor(cfg)
    assert s.check_inputs(0.05, "attitude") is None
    assert "stale input: imu" in s.check_inputs(0.2, "imu")
    assert s.check_measurement(_meas()) is None
    assert "tilt" in s.check_measurement(_meas(euler=(math.radians(40), math.radians(30), 0.0)))
    assert "geofence" in s.check_measurement(_meas(pos=(31.0, 0.0, -2.0)))
    assert "non-finite" in s.check_measurement(_meas(pos=(math.nan, 0.0, -2.0)))
    good = ControlOutput(AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.5))
    assert s.check_output(good, 0.0) is None
    assert "non-finite command" in s.check_output(ControlOutput(AttitudeTarget((math.nan, 0, 0, 0), 0.5)), 0.0)
    sick = ControlOutput(good.setpoint, StateEstimate(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), healthy=False))
    assert s.check_output(sick, 1.0) is None            # within observer_unhealthy_max_s
    assert "observer unhealthy" in s.check_output(sick, 1.0 + cfg["observer_unhealthy_max_s"])
    # the observer's own reason, where the caller has it, ends the message
    why = s.check_output(sick, 1.1 + cfg["observer_unhealthy_max_s"], observer_reason="rate estimate far from the gyro")
    assert why.startswith("observer unhealthy") and why.endswith(": rate estimate far from the gyro"), why
    assert s.check_output(good, 2.0) is None            # recovered: the timer restarts


def test_config_errors_name_file_key_and_range(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("loop:\n  rate_hz: 5000\n")
    with pytest.raises(ConfigError) as e:
        load_settings(p)
    assert "loop.rate_hz" in str(e.value) and "1000" in str(e.value) and str(p) in str(e.value)
    p.write_text("safety:\n  geofence:\n    min_ned_m: [0, 0, 0]\n    max_ned_m: [0, 1, 1]\n")
    with pytest.raises(ConfigError, match="min_ned_m"):
        load_settings(p)
    p.write_text("controller:\n  output: servos\n")
    with pytest.raises(ConfigError, match="controller.output"):
        load_settings(p)
    p.write_text("flight:\n  arm: yes\n")
    with pytest.raises(ConfigError, match="unknown key"):
        load_settings(p)


@pytest.mark.parametrize("argv", [
    ["fly", "--config", "/nonexistent/companion.yaml"],
    ["fly", "--controller", "no_such_controller", "--link", "udpin://127.0.0.1:0"],
    ["fly", "--gains", "no_such_gains_file", "--link", "udpin://127.0.0.1:0"],
    ["fly", "--link", "udpin://127.0.0.1:0", "--scenario", "no_such_scenario"],
    ["fly", "--link", "no_such_link_file"],
    ["fly", "--link", "udpin://127.0.0.1:0", "--rate", "0"],
    ["plot", "/nonexistent/logdir"],
])
def test_cli_config_errors_exit_2_before_anything_runs(argv, tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion.cli", *argv, "--log" if argv[0] == "fly" else "--no-plots",
                        *([str(tmp_path / "log")] if argv[0] == "fly" else [])],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "configuration error" in r.stderr
    assert not (tmp_path / "log").exists()     # nothing ran, no log directory


def test_signal_log_round_trips_through_mcap_and_the_csv_export(tmp_path):
    log = SignalLog(tmp_path / "signals.mcap", flush_rows=2)
    log.append({"t_s": 0.0, "phase": "PRESTREAM"}, {})
    log.append({"t_s": 0.004, "phase": "FLY", "meas_x": 1.5, "sent": 1}, {"s_x": 0.25, "healthy": 1.0})
    log.append({"t_s": 0.008, "phase": "FLY", "meas_x": math.nan, "sent": 0}, {"s_x": -0.5})
    log.append({"t_s": 1234.567891, "phase": "NEW_PHASE", "meas_x": "garbage"}, {"s_x": 0.1, "other": 2.0})
    log.close()
    assert log.unknown_phases == {"NEW_PHASE": 1} and log.bad_values == 1 and log.dropped_signal_names == {"other"}
    for source in (tmp_path, tmp_path / "signals.mcap"):
        cols = read_signals(source)
        assert list(cols["phase"]) == ["PRESTREAM", "FLY", "FLY", "?"]
        assert cols["meas_x"][1] == 1.5 and math.isnan(cols["meas_x"][2]) and math.isnan(cols["meas_x"][3])
        assert list(cols["sig_s_x"][1:3]) == [0.25, -0.5] and math.isnan(cols["sig_healthy"][2])
        assert cols["t_s"][3] == 1234.567891            # times as float64
    sel = read_signals(tmp_path, phases=("FLY",), sent_only=True, columns=["meas_x"])
    assert set(sel) == {"t_s", "meas_x"} and list(sel["meas_x"]) == [1.5]
    # the CSV export: the old header, float32 values in their shortest form, NaN as an empty field
    assert export_csv(tmp_path, tmp_path / "signals.csv") == 4
    lines = (tmp_path / "signals.csv").read_text().splitlines()
    assert lines[0].split(",")[:4] == ["t_s", "t_traj_s", "t_local_s", "phase"]
    assert lines[0].split(",")[-2:] == ["sig_healthy", "sig_s_x"]
    assert lines[2].split(",")[11] == "1.5" and lines[2].split(",")[-1] == "0.25"
    back = read_signals(tmp_path / "signals.csv")
    for k, v in read_signals(tmp_path).items():
        if k in ("t_s", "t_traj_s", "t_local_s"):
            np.testing.assert_array_equal(back[k], v)
        elif k != "phase":
            np.testing.assert_array_equal(back[k].astype(np.float32), v.astype(np.float32))


def test_a_signal_log_cut_by_a_kill_reads_to_its_last_flushed_chunk_and_tools_decode_it(tmp_path):
    """A SIGKILL leaves no MCAP summary: what was flushed (every LOG_FLUSH_S) still reads; and
    the messages decode with mcap-ros2-support (the ros2msg/CDR decoding Foxglove and PlotJuggler
    apply) to the same values as the reader's."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rng = np.random.default_rng(1)
    log = SignalLog(tmp_path / "signals.mcap")
    for i in range(600):
        log.append({"t_s": i * 0.004, "phase": "FLY", "meas_z": float(rng.normal())}, {"s_z": float(rng.normal())})
        if i == 299:
            log.flush()
    log.close()
    data = (tmp_path / "signals.mcap").read_bytes()
    with open(tmp_path / "signals.mcap", "rb") as f:
        decoded = [(m.log_time, d.meas_z, d.sig_s_z, d.phase) for _, _, m, d in
                   make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    cols = read_signals(tmp_path)
    assert len(decoded) == 600 and decoded[7][0] == int(7 * 0.004 * 1e9)
    assert [d[1] for d in decoded] == cols["meas_z"].tolist() and [d[2] for d in decoded] == cols["sig_s_z"].tolist()
    assert {d[3] for d in decoded} == {8}               # PHASE_FLY
    # cut anywhere (no summary, a chunk cut short): a prefix of the rows, the first chunk whole once past it
    got = []
    for k in range(1, 20):
        cut = tmp_path / f"cut{k}"
        cut.mkdir()
        (cut / "signals.mcap").write_bytes(data[: len(data) * k // 20])
        try:
            c = read_signals(cut)
        except ValueError:          # cut before the log's metadata: not a signal log yet
            got.append(0)
            continue
        n = len(c["t_s"])
        assert c["t_s"].tolist() == cols["t_s"][:n].tolist()
        got.append(n)
    assert got == sorted(got) and got[0] == 0 and 300 in got, got      # the first chunk, then both


def test_export_csv_and_companion_plot_of_an_old_csv_folder_score_the_same(tmp_path):
    """`companion export-csv DIR` writes the old CSV; a folder holding only that CSV (a log from
    before the MCAP) is still scored by `companion plot`, to the MCAP's table within float32's
    rounding; and the streamed evaluation (blocks of rows, flight.npz capped) gives the table of
    the whole log scored at once."""
    import json

    from companion.analysis.metrics import mse_table
    from companion.app import evaluation
    from companion.app.evaluation import flightlog_from_columns, stream_flight

    rng = np.random.default_rng(7)
    mc, old = tmp_path / "mcap", tmp_path / "old"
    mc.mkdir()
    old.mkdir()
    log = SignalLog(mc / "signals.mcap")
    for i in range(2500):
        t = i * 0.004
        phase = "TAKEOFF" if i < 200 else "FLY"
        base = {"t_s": 10.0 + t, "t_traj_s": t - 0.8, "phase": phase, "sent": 1,
                "ref_x": 1.0, "ref_y": 2.0, "ref_z": -2.0, "ref_yaw": 0.1,
                "meas_x": 1.0 + 0.05 * rng.normal(), "meas_y": 2.0 + 0.05 * rng.normal(), "meas_z": -2.0,
                "meas_phi": 0.01 * rng.normal(), "meas_theta": 0.0, "meas_psi": 0.1, "meas_p": 0.0,
                "meas_q": 0.0, "meas_r": 0.0}
        log.append(base, {"phi_d": 0.0, "theta_d": 0.0, "psi_d": 0.1})
    log.close()
    r = subprocess.run([sys.executable, "-m", "companion.cli", "export-csv", str(mc), "-o", str(old / "signals.csv")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and "2500 rows" in r.stdout, r.stderr
    tables = {}
    for d in (mc, old):
        r = subprocess.run([sys.executable, "-m", "companion.cli", "plot", str(d), "--no-plots"],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 0, r.stderr
        tables[d.name] = json.loads((d / "metrics.json").read_text())["mse"]
    a, b = tables["mcap"]["estimated"], tables["old"]["estimated"]
    assert tables["mcap"]["samples"] == tables["old"]["samples"] == 2300
    for k in ("x", "y", "phi"):
        assert a[k] > 0 and abs(a[k] - b[k]) <= 1e-6 * a[k], (k, a[k], b[k])
    # streamed in small blocks, at most 1000 rows kept: the same table as all the rows at once
    whole = mse_table(flightlog_from_columns(read_signals_fly(mc)))
    old_rows = evaluation.EVAL_BLOCK_ROWS
    evaluation.EVAL_BLOCK_ROWS = 333
    try:
        table, kept = stream_flight(mc, keep_max_rows=1000)
    finally:
        evaluation.EVAL_BLOCK_ROWS = old_rows
    assert table["samples"] == whole["samples"] == 2300 and table["window_s"] == whole["window_s"]
    for k in ("x", "y", "phi"):
        assert table["estimated"][k] == pytest.approx(whole["estimated"][k], rel=1e-12)
    # every 3rd scored row (2500 rows in the log / 1000), whatever the block boundaries
    assert kept.meta["decimated_every"] == 3 and kept["t"].tolist() == read_signals_fly(mc)["t_traj_s"][::3].tolist()


def test_the_tlog_keeps_one_in_n_of_the_decimated_ids_and_every_other_frame(tmp_path):
    """link.set_tlog_decimation (the flight sets it from link.tlog_control_rate_hz): 1 frame in
    n of those message ids, the first one kept, every frame of the others, sent or received."""
    import asyncio

    from companion.link import MavlinkLink
    from test_companion_support import free_udp_port, read_tlog

    async def main():
        link = await MavlinkLink.open(f"udpin://127.0.0.1:{free_udp_port()}", source_system=1,
                                      source_component=191, tlog_path=str(tmp_path / "f.tlog"))
        try:
            link.set_tlog_decimation({mavlink2.MAVLINK_MSG_ID_ATTITUDE: 25})
            mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
            for i in range(250):
                link._log_frame(mav.attitude_encode(4 * i, 0, 0, 0, 0, 0, 0).pack(mav))
                if i % 50 == 0:
                    link._log_frame(mav.heartbeat_encode(18, 12, 0, 0, 0).pack(mav))
        finally:
            await link.close()

    asyncio.run(main())
    msgs = [m for _, m in read_tlog(tmp_path / "f.tlog")]
    att = [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]
    assert att == [4 * i for i in range(0, 250, 25)]
    assert sum(m.get_type() == "HEARTBEAT" for m in msgs) == 5


def read_signals_fly(d):
    return read_signals(d, phases=("FLY",), sent_only=True)


def test_landing_reference_is_continuous_and_ends_creeping_below_the_ground(tmp_path):
    """0.3 m below the take-off height (LAND_BELOW_M), then on down at LAND_CREEP_M_S until the
    touchdown is seen: a vehicle whose height reads low is still in the air there."""
    from companion.app.flight import Flight
    from companion.app.flight_defs import LAND_BELOW_M, LAND_CREEP_M_S
    from companion.messages import TrajectoryPoint

    f = Flight(load_settings(), controller=None, trajectory=None, duration_s=1.0, log_dir=tmp_path)
    f._z_ground = 0.0
    f._land_from = TrajectoryPoint(0.0, (6.0, 1.0, -5.0), (0.3, 1.2, -0.1), yaw_rad=0.2)
    r0 = f._land_reference(0.0, 100.0)
    assert r0.pos_ned_m == pytest.approx(f._land_from.pos_ned_m)
    assert r0.vel_ned_m_s == pytest.approx(f._land_from.vel_ned_m_s)
    prev = r0
    t_below = None
    for k in range(1, 3000):          # 12 s: braking, then 5.3 m down at 0.7 m/s, then the creep
        r = f._land_reference(k * 0.004, 100.0)
        step = max(abs(a - b) for a, b in zip(r.pos_ned_m, prev.pos_ned_m))
        assert step < 0.004 * 1.3 and r.yaw_rad == 0.2          # no jumps: at most ~v*dt per cycle
        jolt = max(abs(a - b) for a, b in zip(r.acc_ned_m_s2, prev.acc_ned_m_s2))
        assert jolt < 0.01                                        # nor steps in the acceleration
        assert math.hypot(*r.acc_ned_m_s2[:2]) <= 1.0 + 1e-9     # braking within 1 m/s^2
        if t_below is None and r.pos_ned_m[2] >= LAND_BELOW_M:
            t_below = k * 0.004
        prev = r
    assert t_below is not None and t_below < 11.0
    assert prev.vel_ned_m_s == (0.0, 0.0, LAND_CREEP_M_S)
    assert prev.pos_ned_m[2] == pytest.approx(LAND_BELOW_M + LAND_CREEP_M_S * (2999 * 0.004 - t_below))
    f.signals.close()
    f.events.close()


@pytest.mark.parametrize("roll_deg, pitch_deg, refused", [(0.0, 0.0, False), (12.0, -12.0, False),
                                                         (59.5, 0.0, True), (0.0, 25.0, True)])
def test_a_vehicle_that_does_not_stand_level_is_not_taken_off(tmp_path, roll_deg, pitch_deg, refused):
    """safety.start_tilt_max_deg (20): on PX4 SIH an F450 dropped by a landing lay at 59.5 deg
    and PX4 armed it when the next flight asked; the companion refuses (exit 4) instead."""
    from companion.app.flight import Flight
    from companion.app.flight_defs import FlightRefused
    from companion.messages import Measurement
    from companion.trajectories import Hover

    f = Flight(load_settings(), controller=None, trajectory=Hover((0.0, 0.0, 0.0)), duration_s=1.0, log_dir=tmp_path)
    f._prestream_pos = f._pos_filtered = (0.0, 0.0, 0.0)
    m = Measurement(1.0, (math.radians(roll_deg), math.radians(pitch_deg), 0.0), (0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    try:
        if refused:
            with pytest.raises(FlightRefused, match=r"stands tilted .* limit safety.start_tilt_max_deg = 20\)"):
                f._check_start(m)
        else:
            f._check_start(m)
    finally:
        f.signals.close()
        f.events.close()


def test_trajectory_file_or_scenario_and_duration_override(tmp_path):
    from companion.app.fly import build_parts

    p = tmp_path / "t.yaml"
    p.write_text("kind: hover\nposition_ned_m: [1.0, 2.0, -3.0]\ntakeoff_time_s: 2.0\nduration_s: 12.0\n")
    cfg = load_settings(None, {"flight.trajectory": str(p), "controller.name": "cascaded_pid"})
    _, ctrl, traj, duration = build_parts(cfg)
    assert duration == 12.0 and traj.sample(20.0).pos_ned_m == pytest.approx((1.0, 2.0, -3.0))
    assert traj.sample(0.0).pos_ned_m[2] == pytest.approx(0.0)            # it starts on the ground
    cfg = load_settings(None, {"flight.scenario": "nominal", "flight.duration_s": 7.5,
                               "controller.name": "cascaded_pid"})
    _, _, traj, duration = build_parts(cfg)
    assert duration == 7.5 and traj.sample(0.0).pos_ned_m == pytest.approx((6.0, 0.0, 0.0))
    p.write_text("kind: spiral\n")
    with pytest.raises(ConfigError, match="kind"):
        build_parts(load_settings(None, {"flight.trajectory": str(p), "controller.name": "cascaded_pid"}))


def test_an_anchored_trajectory_is_the_trajectory_moved_to_the_takeoff_point():
    from companion.trajectories import Anchor, AnchoredTrajectory, Circle

    circle = Circle()                       # starts at N 6, E 0 on the ground, yaw 0
    p0 = circle.sample(0.0)
    # on the bridge's exact start the reference is the trajectory itself, to the bit
    same = AnchoredTrajectory(circle, Anchor(6.0, 0.0, 0.0, 0.0, p0))
    for t in (0.0, 3.3, 50.0):
        assert same.sample(t) == circle.sample(t)
    # PX4: the vehicle stands at (-0.3, 0.1), its ground at z = 1.2, heading -29 deg
    a = Anchor(-0.3, 0.1, 1.2, math.radians(-29.0), p0, lift_m=1.0)
    moved = AnchoredTrajectory(circle, a)
    q0, q = moved.sample(0.0), moved.sample(7.5)
    assert q0.pos_ned_m == pytest.approx((-0.3, 0.1, 1.2 - 1.0))
    assert math.degrees(q0.yaw_rad) == pytest.approx(-29.0)
    base = circle.sample(7.5)
    assert [u - v for u, v in zip(q.pos_ned_m, base.pos_ned_m)] == pytest.approx([-6.3, 0.1, 0.2])
    assert q.vel_ned_m_s == base.vel_ned_m_s and q.acc_ned_m_s2 == base.acc_ned_m_s2   # not rotated
    assert a.as_dict()["takeoff_ned_m"] == [-0.3, 0.1, 1.2] and a.as_dict()["lift_m"] == 1.0
    kept = Anchor(-0.3, 0.1, 1.2, 2.0, p0, keep_heading=False)
    assert AnchoredTrajectory(circle, kept).sample(1.0).yaw_rad == 0.0
    with pytest.raises(ValueError, match="anchor must be finite"):
        Anchor(float("nan"), 0.0, 0.0, 0.0, p0)


def test_the_stream_rule_flies_what_px4_gives_and_refuses_what_the_controller_cannot_fly(tmp_path):
    from companion.app.flight import Flight, FlightRefused
    from companion.trajectories import Hover

    f = Flight(load_settings(), controller=None, trajectory=Hover((0.0, 0.0, 0.0)), duration_s=1.0, log_dir=tmp_path)
    # PX4 v1.15 SITL: ATTITUDE/HIGHRES_IMU from a 250 Hz IMU, LOCAL_POSITION_NED from a 100 Hz EKF
    f.stream_ceilings_hz = {"ATTITUDE": 250.0, "HIGHRES_IMU": 250.0, "LOCAL_POSITION_NED": 100.0}
    f._stream_ceiling_why = {"ATTITUDE": "IMU_INTEG_RATE 250 Hz", "HIGHRES_IMU": "IMU_INTEG_RATE 250 Hz",
                             "LOCAL_POSITION_NED": "EKF2_PREDICT_US 10000 us"}
    assert f.stream_expectation("LOCAL_POSITION_NED")[:2] == (50.0, 50.0)

    def arrive(hz):
        for name, s in (("ATTITUDE", f.telem.attitude), ("HIGHRES_IMU", f.telem.imu),
                        ("LOCAL_POSITION_NED", f.telem.position)):
            s.window = [10.0 + i / hz[name] for i in range(int(hz[name]) + 1)]

    arrive({"ATTITUDE": 215, "HIGHRES_IMU": 235, "LOCAL_POSITION_NED": 104})     # measured on SITL
    f._verify_streams()
    # below what a healthy link gives (PX4 over a serial line shares its TX budget) but above
    # what the controller needs: flown, with a warning naming the stream
    arrive({"ATTITUDE": 110, "HIGHRES_IMU": 125, "LOCAL_POSITION_NED": 124})
    f._verify_streams()
    arrive({"ATTITUDE": 60, "HIGHRES_IMU": 235, "LOCAL_POSITION_NED": 104})
    with pytest.raises(FlightRefused, match=r"ATTITUDE arrives at 60 Hz \(asked 250 Hz\); the controller "
                                            r"needs >= 100 Hz"):
        f._verify_streams()
    f.events.close()
    warnings = [line for line in (tmp_path / "events.jsonl").read_text().splitlines() if '"warning"' in line]
    assert len(warnings) == 1 and "ATTITUDE arrives at 110 Hz" in warnings[0], warnings
    assert "a healthy link gives >= 125 Hz" in warnings[0]


def test_an_estimator_heading_reset_moves_the_reference_yaw_not_the_vehicle(tmp_path):
    """PX4 SIH's EKF2 stepped its heading by 10 deg in one 4 ms sample about 1 m after take-off
    (the gyro turned 0.001 deg): the reference follows such a step, a real turn it does not."""
    from companion.app.flight import Flight
    from companion.trajectories import Anchor, AnchoredTrajectory, Hover

    hover = Hover()
    f = Flight(load_settings(), controller=None, trajectory=hover, duration_s=1.0, log_dir=tmp_path)
    f.anchor = Anchor(0.0, 0.0, 0.0, 0.3, hover.sample(0.0))
    f.trajectory = AnchoredTrajectory(hover, f.anchor)

    def meas(t, yaw, r):
        return Measurement(t, (0.0, 0.0, yaw), (0.0, 0.0, r), (0.0, 0.0, -1.0), (0.0, 0.0, 0.0))

    f._check_heading_reset(meas(1.000, 0.3, 0.0), meas(1.004, 0.3 + math.radians(-10.1), 0.0), 0.004)
    assert f.trajectory.sample(2.0).yaw_rad == pytest.approx(0.3 - math.radians(10.1))
    assert len(f.heading_resets) == 1
    # a real turn at 200 deg/s (PX4's MC_YAWRATE_MAX) moves the yaw 0.8 deg a sample: not a reset
    r = math.radians(200.0)
    f._check_heading_reset(meas(2.000, 0.1, r), meas(2.004, 0.1 + r * 0.004, r), 0.004)
    assert len(f.heading_resets) == 1
    # across ±π
    f._check_heading_reset(meas(3.000, math.pi - 0.01, 0.0), meas(3.004, -math.pi + 0.01, 0.0), 0.004)
    assert len(f.heading_resets) == 1
    f.events.close()


@pytest.mark.parametrize("name", ["ndi_ftsmc", "ndi_ftsmc_slnn", "cascaded_pid"])
@pytest.mark.parametrize("output", ["rates", "attitude", "actuators"])
def test_the_output_check_reads_the_healthy_signal_the_log_gets(name, output):
    """The output check reads the NDI-FTSMC's lazy signals (CycleSignals.get) without making them
    a dict: the same value as the dict's "healthy", for every controller, mode and the safe
    output; every observer signal is named obs_* (none can shadow a controller key in the dict)."""
    from companion.app.safety import _healthy_signal, observer_healthy
    from companion.control.registry import make_controller
    from companion.messages import TrajectoryPoint
    from companion.vehicle import load_vehicle

    ctrl = make_controller(name, load_vehicle("f450"), None, output)
    obs = getattr(ctrl, "observer", None)
    ref = TrajectoryPoint(0.0, (0.0, 0.0, -2.0))
    meas = [Measurement(0.004 * k, (0.01, -0.02, 0.1), (0.1, 0.0, -0.1), (0.0, 0.0, -1.9), (0.0, 0.0, 0.0),
                        (0.0, 0.0, -9.81)) for k in range(1, 6)]
    meas.append(dataclasses.replace(meas[-1], t_s=0.028, euler_rad=(math.nan, 0.0, 0.0)))   # the safe output
    ctrl.reset(meas[0])
    seen = set()
    for m in meas:
        out = ctrl.update(m, ref)
        fast, verdict = _healthy_signal(out.signals), observer_healthy(out)
        assert fast == (dict(out.signals).get("healthy") if out.signals else None)
        assert verdict == observer_healthy(out)           # (now with the dict made)
        seen.add(fast)
        if obs is not None:
            assert all(k.startswith("obs_") for k in obs.signals()), sorted(obs.signals())
    assert 0.0 in seen or name == "cascaded_pid"
