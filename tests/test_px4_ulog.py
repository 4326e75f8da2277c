"""sim_bridge.px4_ulog's reading of PX4's offboard stream and mode (offboard_exit), on the topics
as pyulog gives them; the same reading on a real PX4's ULog is in test_px4_companion (the DDS
takeover and guard)."""

import numpy as np
import pytest

from sim_bridge.px4_ulog import NAV_STATE_OFFBOARD, UlogError, offboard_exit_of

POSCTL, HOLD = 2, 4


def _status(pairs):
    """vehicle_status as (t_s, nav_state) pairs."""
    return {"timestamp": np.array([round(t * 1e6) for t, _ in pairs], dtype=np.uint64),
            "nav_state": np.array([n for _, n in pairs], dtype=np.uint8)}


def _stream(t0_s, t1_s, period_s=0.1):
    return {"timestamp": np.round(np.arange(t0_s, t1_s + 1e-9, period_s) * 1e6).astype(np.uint64)}


def test_the_first_exit_after_the_first_entry_and_the_streams_last_sample():
    st = _status([(1.0, HOLD), (5.0, NAV_STATE_OFFBOARD), (5.5, NAV_STATE_OFFBOARD), (9.02, POSCTL),
                  (9.5, POSCTL), (12.0, NAV_STATE_OFFBOARD), (14.0, HOLD)])
    x = offboard_exit_of(st, _stream(4.0, 9.0), "here")
    assert x["t_entered_s"] == pytest.approx(5.0) and x["t_left_s"] == pytest.approx(9.02)
    assert x["nav_state_after"] == POSCTL
    assert x["last_offboard_control_mode_s"] == pytest.approx(9.0)
    assert x["period_s"] == pytest.approx(0.1)


def test_a_stream_that_went_on_after_the_exit_is_read_as_such():
    st = _status([(5.0, NAV_STATE_OFFBOARD), (9.0, POSCTL)])
    x = offboard_exit_of(st, _stream(4.0, 11.0), "here")
    assert x["last_offboard_control_mode_s"] - x["t_left_s"] == pytest.approx(2.0)


@pytest.mark.parametrize("pairs, stream, says", [
    ([(1.0, HOLD), (2.0, POSCTL)], _stream(1.0, 2.0), "never in OFFBOARD"),
    ([(1.0, HOLD), (2.0, NAV_STATE_OFFBOARD), (3.0, NAV_STATE_OFFBOARD)], _stream(1.0, 3.0), "never left OFFBOARD"),
    ([(1.0, NAV_STATE_OFFBOARD), (2.0, POSCTL)], {"timestamp": np.array([], dtype=np.uint64)}, "no offboard stream"),
    ([(1.0, NAV_STATE_OFFBOARD), (2.0, POSCTL)], None, "no offboard stream"),
])
def test_what_cannot_be_read_is_said_naming_the_file(pairs, stream, says):
    with pytest.raises(UlogError, match=f"^f.ulg: PX4 .*{says}|^f.ulg: .*{says}"):
        offboard_exit_of(_status(pairs), stream, "f.ulg")


def _commands(rows):
    """vehicle_command as (t_s, command, param2, param3, source_component) rows."""
    return {"timestamp": np.array([round(r[0] * 1e6) for r in rows], dtype=np.uint64),
            "command": np.array([r[1] for r in rows], dtype=np.uint32),
            "param2": np.array([r[2] for r in rows], dtype=np.float32),
            "param3": np.array([r[3] for r in rows], dtype=np.float32),
            "source_system": np.ones(len(rows), dtype=np.uint8),
            "source_component": np.array([r[4] for r in rows], dtype=np.uint8)}


def test_the_mode_commands_in_offboard_up_to_the_exit_and_the_setpoints_last_sample_before_it():
    """The guard's reading (test_px4_companion, the DDS guard): the DO_SET_MODE commands PX4 got
    while in OFFBOARD up to its exit (not the one that entered it, not those after, not other
    commands), and the setpoint topic's last sample before the exit (PX4's own controllers
    publish it again after)."""
    st = _status([(1.0, HOLD), (5.0, NAV_STATE_OFFBOARD), (9.104, HOLD)])
    cmds = _commands([(4.98, 176, 6, 0, 191), (6.0, 400, 0, 0, 191), (9.084, 176, 4, 3, 191),
                      (9.104, 176, 4, 3, 191), (9.136, 176, 4, 3, 191)])
    sp = _stream(5.0, 9.0, 0.02)
    sp["timestamp"] = np.concatenate([sp["timestamp"], np.array([9108000, 9112000], dtype=np.uint64)])
    x = offboard_exit_of(st, _stream(4.0, 9.0), "here", commands=cmds, setpoint=sp)
    assert [(c["t_s"], c["main_mode"], c["sub_mode"], c["source_component"]) for c in x["mode_commands"]] == \
        [(pytest.approx(9.084), 4, 3, 191), (pytest.approx(9.104), 4, 3, 191)]
    assert x["last_setpoint_s"] == pytest.approx(9.0) and x["setpoint_period_s"] == pytest.approx(0.02)
    assert offboard_exit_of(st, _stream(4.0, 9.0), "here")["mode_commands"] == []
    with pytest.raises(UlogError, match="^f.ulg: PX4 logged none of the setpoint topic while in OFFBOARD"):
        offboard_exit_of(st, _stream(4.0, 9.0), "f.ulg", setpoint=_stream(10.0, 11.0))


def test_when_px4_itself_flagged_the_stream_lost_after_the_entry():
    st = _status([(5.0, NAV_STATE_OFFBOARD), (9.104, HOLD)])
    ff = {"timestamp": np.array([2000000, 4900000, 9032000, 9212000, 9700000], dtype=np.uint64),
          "offboard_control_signal_lost": np.array([1, 0, 0, 1, 1], dtype=np.uint8)}
    x = offboard_exit_of(st, _stream(4.0, 9.0), "here", failsafe=ff)
    assert x["lost_s"] == pytest.approx(9.212)          # after the exit too: Hold came first
    ff["offboard_control_signal_lost"][3:] = 0
    assert offboard_exit_of(st, _stream(4.0, 9.0), "here", failsafe=ff)["lost_s"] is None
