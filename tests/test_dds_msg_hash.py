"""PX4's message-format hash (companion.dds.msg_hash) against the values real PX4 answered.

No PX4 needed: the constants below are what PX4 itself sent in ``MessageFormatResponse`` on
2026-12-24, from PX4 v1.15.3 SITL (PX4-Autopilot release/1.15, commit 03b4ad46; the build in
``../shared/px4-sitl``, SIH) through eProsima's Micro XRCE-DDS Agent v2.3.0
(``../shared/xrce-agent``), asked by a CycloneDDS 11.0.1 writer on
``rt/fmu/in/message_format_request`` with ``protocol_version = 1``. They are hashes of the .msg
files of that build, ``../shared/px4-sitl/msg-v1.15.3/msg``.
"""

import shutil
from pathlib import Path

import pytest

from companion.config import repo_root
from companion.dds.msg_hash import (
    check_message_formats, hash_32_fnv1a, message_fields_text, message_hash)

MSG_DIR = repo_root().parent / "shared" / "px4-sitl" / "msg-v1.15.3" / "msg"

# {message: PX4 v1.15.3's message_hash} as PX4 answered it (topic asked in the comment)
PX4_V1_15_3_HASHES = {
    "VehicleCommand": 0xCBA514AF,           # /fmu/in/vehicle_command
    "VehicleTorqueSetpoint": 0x67088E65,    # /fmu/in/vehicle_torque_setpoint
    "VehicleThrustSetpoint": 0x67088E65,    # /fmu/in/vehicle_thrust_setpoint (same fields)
    "OffboardControlMode": 0x2FF32960,      # /fmu/in/offboard_control_mode
    "ActuatorMotors": 0xCABC4D45,           # /fmu/in/actuator_motors
    "VehicleRatesSetpoint": 0x79992167,     # /fmu/in/vehicle_rates_setpoint
    "VehicleAttitudeSetpoint": 0x8FE976CB,  # /fmu/in/vehicle_attitude_setpoint
    "VehicleStatus": 0xA492864E,            # /fmu/out/vehicle_status
    "VehicleOdometry": 0x3AF07476,          # /fmu/out/vehicle_odometry, /fmu/in/vehicle_visual_odometry
    "VehicleAttitude": 0x0AC1F7CD,          # /fmu/out/vehicle_attitude
    "VehicleLocalPosition": 0x2BE8BCB6,     # /fmu/out/vehicle_local_position
    "VehicleLandDetected": 0x4C30E23F,      # /fmu/out/vehicle_land_detected
    "VehicleControlMode": 0x25A90612,       # /fmu/in/config_control_setpoints
    # nested types: PositionSetpoint x3, EscReport[8], Event[5], TrajectoryBezier[5],
    # TrajectoryWaypoint[5]
    "PositionSetpointTriplet": 0xC8515211,  # /fmu/out/position_setpoint_triplet
    "EscStatus": 0xABBD16F2,                # /fmu/out/esc_status
    "ArmingCheckReply": 0x03EA8A66,         # /fmu/out/arming_check_reply
    "VehicleTrajectoryBezier": 0xEEAA6EC3,  # /fmu/out/vehicle_trajectory_bezier
    "VehicleTrajectoryWaypoint": 0xD15322F7,  # /fmu/out/vehicle_trajectory_waypoint_desired
}

needs_msgs = pytest.mark.skipif(not MSG_DIR.is_dir(),
                                reason=f"PX4 v1.15.3 message definitions not at {MSG_DIR}")


def test_fnv1a_reference_values():
    # FNV-1a 32 test vectors (Fowler/Noll/Vo): "" -> offset basis, "a", "foobar"
    assert hash_32_fnv1a("") == 0x811C9DC5
    assert hash_32_fnv1a("a") == 0xE40C292C
    assert hash_32_fnv1a("foobar") == 0xBF9CF968


@needs_msgs
@pytest.mark.parametrize("name", sorted(PX4_V1_15_3_HASHES))
def test_hash_equals_what_px4_v1_15_3_answered(name):
    assert message_hash(MSG_DIR, name) == PX4_V1_15_3_HASHES[name]


@needs_msgs
def test_fields_text_is_pxs_format_with_nested_fields_once():
    text = message_fields_text(MSG_DIR, "EscStatus")
    lines = text.splitlines()
    assert lines[0] == "uint64 timestamp"
    assert "EscReport[8] esc" in lines
    # the nested type's fields follow its field, once for the whole array
    i = lines.index("EscReport[8] esc")
    assert lines[i + 1] == "uint64 timestamp"
    assert text.count("esc_rpm") == 1
    assert not any("=" in line for line in lines)  # no constants


def _copy(tmp_path, *names):
    for n in names:
        shutil.copy(MSG_DIR / f"{n}.msg", tmp_path / f"{n}.msg")
    return tmp_path


def _edit(path: Path, old: str, new: str):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


@needs_msgs
@pytest.mark.parametrize("old,new", [
    ("float32[3] xyz", "float32[3] xyz\nfloat32 extra"),  # a field added
    ("float32[3] xyz", "float64[3] xyz"),                 # a type changed
    ("float32[3] xyz", "float32[4] xyz"),                 # an array length changed
    ("float32[3] xyz", "float32[3] xyzw"),                # a field renamed
])
def test_a_changed_field_changes_the_hash(tmp_path, old, new):
    d = _copy(tmp_path, "VehicleTorqueSetpoint")
    _edit(d / "VehicleTorqueSetpoint.msg", old, new)
    assert message_hash(d, "VehicleTorqueSetpoint") != PX4_V1_15_3_HASHES["VehicleTorqueSetpoint"]


@needs_msgs
def test_comments_and_constants_do_not_count(tmp_path):
    # they do not change the wire format, and PX4's generator leaves them out
    d = _copy(tmp_path, "VehicleCommand")
    p = d / "VehicleCommand.msg"
    p.write_text("# a new comment\nuint16 VEHICLE_CMD_NEW_THING = 9999 # a new constant\n"
                 + p.read_text().replace("uint64 timestamp", "uint64 timestamp   # edited"))
    assert message_hash(d, "VehicleCommand") == PX4_V1_15_3_HASHES["VehicleCommand"]


@needs_msgs
def test_a_changed_nested_field_changes_the_outer_hash(tmp_path):
    d = _copy(tmp_path, "PositionSetpointTriplet", "PositionSetpoint")
    assert message_hash(d, "PositionSetpointTriplet") == PX4_V1_15_3_HASHES["PositionSetpointTriplet"]
    _edit(d / "PositionSetpoint.msg", "float32 yaw", "float64 yaw")
    assert message_hash(d, "PositionSetpointTriplet") != PX4_V1_15_3_HASHES["PositionSetpointTriplet"]


@needs_msgs
def test_missing_nested_definition_names_the_file(tmp_path):
    d = _copy(tmp_path, "PositionSetpointTriplet")
    with pytest.raises(FileNotFoundError, match=r"PositionSetpoint\.msg.*PositionSetpointTriplet"):
        message_hash(d, "PositionSetpointTriplet")


def test_bad_line_names_file_and_line(tmp_path):
    (tmp_path / "Bad.msg").write_text("uint64 timestamp\nfloat32 a b\n")
    with pytest.raises(ValueError, match=r"Bad\.msg:2"):
        message_hash(tmp_path, "Bad")


def test_self_containing_message_is_refused(tmp_path):
    (tmp_path / "Loop.msg").write_text("uint64 timestamp\nLoop inner\n")
    with pytest.raises(ValueError, match="contains itself"):
        message_hash(tmp_path, "Loop")


# --- the start-up comparison -------------------------------------------------------------

EXPECTED = {"/fmu/in/vehicle_command": 0xCBA514AF, "/fmu/out/vehicle_status": 0xA492864E,
            "/fmu/in/vehicle_torque_setpoint": 0x67088E65}


def test_all_confirmed_is_empty():
    responses = {t: (True, h) for t, h in EXPECTED.items()}
    assert check_message_formats(responses, EXPECTED, Path("/some/msg")) == []


def test_hash_mismatch_names_topic_both_hashes_and_the_folder():
    responses = {t: (True, h) for t, h in EXPECTED.items()}
    responses["/fmu/out/vehicle_status"] = (True, 0x12345678)
    [m] = check_message_formats(responses, EXPECTED, Path("/some/msg"))
    assert (m.topic, m.kind, m.ours, m.px4) == ("/fmu/out/vehicle_status", "hash", 0xA492864E, 0x12345678)
    for part in ("/fmu/out/vehicle_status", "0xa492864e", "0x12345678", "/some/msg",
                 "point the companion at that PX4's msg/ folder"):
        assert part in m.message


def test_unknown_topic_and_no_answer_are_reported_apart():
    # PX4 v1.15.3 answered success = false with message_hash 0x3 (a value it never set) for a
    # topic it has no uORB topic of: that value is not reported as PX4's hash
    responses = {"/fmu/in/vehicle_command": (False, 0x3), "/fmu/out/vehicle_status": None,
                 "/fmu/in/vehicle_torque_setpoint": (True, 0x67088E65)}
    problems = check_message_formats(responses, EXPECTED, Path("/some/msg"))
    assert [(m.topic, m.kind, m.px4) for m in problems] == [
        ("/fmu/in/vehicle_command", "unknown", None), ("/fmu/out/vehicle_status", "no_answer", None)]
    assert "vehicle_command" in problems[0].message and "/some/msg" in problems[0].message
    # a topic absent from the answers is no answer too
    del responses["/fmu/out/vehicle_status"]
    assert [m.kind for m in check_message_formats(responses, EXPECTED, Path("/x"))] == ["unknown", "no_answer"]
