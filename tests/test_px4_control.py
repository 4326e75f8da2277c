"""The emulated PX4 inner loops track attitude and rate setpoints on the simulated F450."""

import dataclasses
import math

import numpy as np
import pytest

from companion.control.cascaded_pid import AttitudeController, Px4Gains, RateController
from companion.frames import euler_to_quat, quat_to_euler
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget
from companion.mixer import Mixer
from companion.vehicle import load_vehicle
from sim_bridge.px4_control import Px4InnerLoops, setpoint_is_valid
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import SimulatedVehicle


@pytest.fixture(scope="module")
def f450():
    return load_vehicle("f450")


def _in_the_air(name="nominal"):
    sc = load_scenario(name)
    return dataclasses.replace(sc, initial={"pos_ned_m": (0.0, 0.0, -20.0), "yaw_rad": 0.0})


def _meas(euler=(0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0), t=0.0):
    return Measurement(t_s=t, euler_rad=euler, gyro_frd_rad_s=gyro, pos_ned_m=(0.0, 0.0, -5.0),
                       vel_ned_m_s=(0.0, 0.0, 0.0), quat=euler_to_quat(*euler))


def test_rate_step_response(f450):
    sim = SimulatedVehicle(_in_the_air(), f450)
    hover = f450.hover_thrust_normalised
    p_log, t_log = [], []
    for _ in range(100):   # 0.4 s of a 1 rad/s roll-rate step
        st, meas = sim.advance(RatesTarget((1.0, 0.0, 0.0), hover))
        p_log.append(st.rates_frd_rad_s)
        t_log.append(st.t_s)
    p = np.array(p_log)
    t = np.array(t_log)
    rise = t[np.argmax(p[:, 0] >= 0.9)]
    # docs/evaluation.md: "a 1 rad/s step reaches 90 % in 0.072 s, 6.5 % overshoot" (PX4's default
    # gains on this airframe: ~25 s⁻¹ loop, 30 ms motors). Deterministic (nominal: no noise, no
    # wind): 3 runs of 2026-12-23 gave 0.072 s (18 control periods) and a peak of 1.06474 rad/s,
    # so the bounds are the printed precision (half a 4 ms period; 0.05 % of overshoot), not a
    # spread: a rate gain moved by a few % fails them (before: 0.02 < rise < 0.15, peak < 1.15)
    assert abs(rise - 0.072) <= 0.002, rise
    assert abs(100.0 * (p[:, 0].max() - 1.0) - 6.5) <= 0.05, p[:, 0].max()
    assert np.abs(p[t > 0.15, 0] - 1.0).max() < 0.08
    assert np.abs(p[:, 1:]).max() < 0.1  # little cross-coupling


def test_attitude_setpoint_converges(f450):
    sim = SimulatedVehicle(_in_the_air(), f450)
    target = (math.radians(10.0), math.radians(-5.0), math.radians(20.0))
    sp = AttitudeTarget(q=euler_to_quat(*target), thrust_norm=f450.hover_thrust_normalised)
    for _ in range(500):   # 2 s
        st, _ = sim.advance(sp)
    assert st.euler_rad == pytest.approx(target, abs=math.radians(0.5))
    assert sim.inner.rejected == 0


def test_attitude_yaw_rate_feed_forward():
    ac = AttitudeController()
    q = euler_to_quat(0.0, 0.0, 0.3)
    assert ac.update(q, q, 0.5) == pytest.approx((0.0, 0.0, 0.5))
    # tilted: the world z axis seen from the body gets the feed-forward
    q = euler_to_quat(0.2, 0.0, 0.0)
    rates = ac.update(q, q, 1.0)
    assert rates == pytest.approx((0.0, math.sin(0.2), math.cos(0.2)))
    # rate limits (MC_ROLLRATE_MAX 220 deg/s)
    rates = ac.update(euler_to_quat(0.0, 0.0, 0.0), euler_to_quat(1.2, 0.0, 0.0), 0.0)
    assert rates[0] == pytest.approx(math.radians(220.0))


def test_actuator_target_is_mixed_directly(f450):
    loops = Px4InnerLoops(f450)
    sp = ActuatorTarget((0.1, -0.05, 0.02), 0.4)
    assert loops.motor_commands(sp, _meas()) == Mixer(f450).motor_commands(0.4, (0.1, -0.05, 0.02))


def test_invalid_setpoints_are_rejected_and_counted(f450):
    loops = Px4InnerLoops(f450)
    good = RatesTarget((0.0, 0.0, 0.0), 0.3)
    u_good = loops.motor_commands(good, _meas())
    for bad in (RatesTarget((math.nan, 0.0, 0.0), 0.3), AttitudeTarget((0.0, 0.0, 0.0, 0.0), 0.3),
                ActuatorTarget((0.0, math.inf, 0.0), 0.3)):
        assert not setpoint_is_valid(bad)
        u = loops.motor_commands(bad, _meas(t=0.004))
        assert all(math.isfinite(v) for v in u)
    assert loops.rejected == 3
    assert u == pytest.approx(u_good, abs=1e-3)   # the last good setpoint stayed in force
    fresh = Px4InnerLoops(f450)   # never had a good one: level at hover thrust
    u = fresh.motor_commands(RatesTarget((math.nan, 0.0, 0.0), 0.3), _meas())
    assert sum(u) / 4 == pytest.approx(f450.hover_thrust_normalised)


def test_rate_integrator_does_not_wind_up_against_saturation(f450):
    loops = Px4InnerLoops(f450)
    for k in range(500):   # a roll rate the vehicle never reaches (it is held still)
        loops.motor_commands(RatesTarget((20.0, 0.0, 0.0), 0.5), _meas(t=k * 0.004))
    # the P term alone saturates roll: the integrator is frozen in that direction
    assert loops.rate.rate_int[0] == pytest.approx(0.0, abs=0.02)


# --- PX4's allocation, gyro filters, thrust model, parameters (sim_bridge.px4_control) ----------

def test_allocator_normalisation_is_px4s(f450):
    """PX4's normalised pseudo-inverse for the X quad: roll/pitch 1 moves each motor by 1/√2,
    yaw 1 by 1, thrust t puts every motor at t (companion.mixer: 1/2, 1/2, t)."""
    from sim_bridge.px4_control import Px4Allocator

    a = Px4Allocator(Mixer(f450))
    s = 1.0 / math.sqrt(2.0)
    assert np.allclose(np.abs(a.mix[:, 0:2]), s) and np.allclose(np.abs(a.mix[:, 2]), 1.0)
    assert np.allclose(a.mix[:, 5], -1.0)
    u, pos, neg = a.allocate(0.3, (0.1, 0.0, 0.0))
    assert u == pytest.approx((0.3 - 0.1 * s, 0.3 + 0.1 * s, 0.3 + 0.1 * s, 0.3 - 0.1 * s))
    assert not any(pos) and not any(neg)
    # same physical roll torque as companion.mixer with a torque √2 larger there
    m = Mixer(f450)
    _, tq = m.controls_from_commands(u)
    assert tq[0] == pytest.approx(0.1 * math.sqrt(2.0))


def test_allocator_desaturation_airmode_off(f450):
    """MC_AIRMODE 0: thrust never raised to make room; roll/pitch kept by lowering thrust at the
    top; at the bottom roll is cut and the axis reported saturated."""
    from sim_bridge.px4_control import Px4Allocator

    a = Px4Allocator(Mixer(f450), airmode=0)
    u, pos, neg = a.allocate(0.95, (0.3, 0.0, 0.0))
    assert max(u) == pytest.approx(1.0) and not pos[0]          # roll kept, thrust lowered
    _, tq = Mixer(f450).controls_from_commands(u)
    assert tq[0] == pytest.approx(0.3 * math.sqrt(2.0))
    u, pos, neg = a.allocate(0.05, (0.3, 0.0, 0.0))
    assert min(u) == pytest.approx(0.0) and pos[0]              # roll reduced: saturated
    assert sum(u) / 4 <= 0.05 + 1e-9                           # thrust not raised
    a2 = Px4Allocator(Mixer(f450), airmode=1)
    u, pos, _ = a2.allocate(0.05, (0.3, 0.0, 0.0))
    assert not pos[0] and sum(u) / 4 > 0.05                     # airmode: thrust raised instead
    with pytest.raises(ValueError, match="MC_AIRMODE"):
        Px4Allocator(Mixer(f450), airmode=3)


def test_thrust_model_factor_inverts_px4s_curve(f450):
    from sim_bridge.px4_control import Px4Allocator

    a = Px4Allocator(Mixer(f450), thr_mdl_fac=0.4)
    for t in (0.0, 0.1, 0.31, 0.8, 1.0):
        c = a.output(t)
        assert 0.4 * c * c + 0.6 * c == pytest.approx(t)
    assert Px4Allocator(Mixer(f450)).output(0.31) == 0.31       # PX4's default 0: linear


def test_gyro_low_pass_is_a_butterworth():
    from sim_bridge.px4_control import LowPass2p

    fs, fc = 250.0, 40.0
    for f_hz, gain in ((1.0, 1.0), (fc, 1.0 / math.sqrt(2.0))):
        lp = LowPass2p(fs, fc)
        y = [lp.apply(math.sin(2 * math.pi * f_hz * k / fs)) for k in range(int(fs * 20))]
        amp = max(abs(v) for v in y[len(y) // 2:])
        assert amp == pytest.approx(gain, rel=0.03)
    assert LowPass2p(fs, 0.0).apply(3.0) == 3.0 and LowPass2p(fs, 200.0).apply(3.0) == 3.0


def test_inner_loops_take_px4_parameters(f450):
    from companion.config import ConfigError

    loops = Px4InnerLoops(f450)
    loops.rate.rate_int[0] = 0.1
    loops.apply_params({"MC_ROLLRATE_P": 0.1, "MC_RR_INT_LIM": 0.05, "MC_AIRMODE": 1, "THR_MDL_FAC": 0.3,
                        "COM_OF_LOSS_T": 2.0})
    assert loops.gains.mc_rollrate_p == 0.1 and loops.allocator.airmode == 1 and loops.allocator.thr_mdl_fac == 0.3
    assert loops.rate.rate_int[0] == pytest.approx(0.05)   # carried on, within the new limit
    with pytest.raises(ConfigError, match="mc_rollrate_p"):
        loops.apply_params({"MC_ROLLRATE_P": -1.0})
    assert loops.gains.mc_rollrate_p == 0.1                # refused: nothing changed


def test_param_store_holds_px4s_inner_loop_defaults(f450):
    from companion.control.cascaded_pid import Px4Gains
    from sim_bridge.params import ParamStore, px4_definitions

    store = ParamStore(px4_definitions(f450))
    g = Px4Gains.from_params({d.name: v for d, v in zip(store.defs, store.values)})
    d = Px4Gains()
    for f in ("mc_roll_p", "mc_yaw_p", "mc_yaw_weight", "mc_rollrate_p", "mc_rollrate_i", "mc_rollrate_d",
              "mc_yawrate_p", "mc_yawrate_i", "mc_rr_int_lim", "mc_yawrate_max", "mc_airmode",
              "imu_gyro_cutoff", "imu_dgyro_cutoff", "thr_mdl_fac"):
        assert getattr(g, f) == pytest.approx(getattr(d, f)), f


def test_position_target_encoding():
    from pymavlink.dialects.v20 import common as mavlink2

    from companion.app.position_target import MASK_PVA_YAW, anchored, encode_position_target
    from companion.messages import TrajectoryPoint

    mav = mavlink2.MAVLink(None, 1, 1)
    r0 = TrajectoryPoint(t_s=0.0, pos_ned_m=(6.0, 0.0, 0.0), vel_ned_m_s=(0.0, 1.0, 0.0),
                         acc_ned_m_s2=(-0.2, 0.0, 0.0), yaw_rad=0.0)
    r = TrajectoryPoint(t_s=1.0, pos_ned_m=(6.0, 1.0, -0.1), vel_ned_m_s=(0.0, 1.0, -0.1),
                        acc_ned_m_s2=(-0.2, 0.0, 0.0), yaw_rad=0.1)
    pt = anchored(r, r0, (0.5, -0.5, -0.02))
    assert pt.pos_ned_m == pytest.approx((0.5, 0.5, -0.12))
    msg = encode_position_target(mav, pt, 1234, 1, 1)
    assert msg.type_mask == MASK_PVA_YAW == 2048 and msg.coordinate_frame == 1
    assert (msg.vx, msg.vy, msg.vz, msg.afx) == pytest.approx((0.0, 1.0, -0.1, -0.2))
    from companion.app.position_target import MASK_P_YAW

    assert encode_position_target(mav, pt, 0, 1, 1, MASK_P_YAW).type_mask == 2048 | 8 | 16 | 32 | 64 | 128 | 256
    with pytest.raises(ValueError, match="non-finite"):
        encode_position_target(mav, anchored(r, r0, (math.nan, 0.0, 0.0)), 0, 1, 1)


def test_px4_position_reference_is_the_companions_climb_then_the_anchored_trajectory():
    """PX4's position-control baseline flies what companion fly flies on PX4: the take-off
    phase (companion.takeoff: the 1 m climb, a hold until settled), then the trajectory
    anchored at the take-off point, heading kept, its clock started when settled."""
    from companion.messages import Measurement
    from companion.takeoff import Takeoff, TakeoffSettings
    from companion.trajectories import Anchor, AnchoredTrajectory, trajectory_from_config
    from sim_bridge.px4_position_flight import PositionFlightPlan, PositionReference

    circle = trajectory_from_config({"kind": "circle", "center_paper_m": [0.0, -6.0, 0.0]})
    plan = PositionFlightPlan(circle, 10.0, takeoff_height_m=1.0, takeoff_time_s=3.0)
    t0 = 100.0
    ref = PositionReference(plan, 0.4, -0.3, 0.05, 0.2, t0)
    anchored = AnchoredTrajectory(circle, Anchor(0.4, -0.3, 0.05, 0.2, circle.sample(0.0), lift_m=1.0))
    twin = Takeoff(anchored.sample(0.0), 0.05, t0, TakeoffSettings(height_m=1.0, climb_time_s=3.0))

    def at(t, pos):
        return Measurement(t, (0.0, 0.0, 0.2), (0.0, 0.0, 0.0), pos, (0.0, 0.0, 0.0))

    phase, p = ref.sample(at(t0 + 1.0, (0.4, -0.3, 0.0)))
    twin.update(at(t0 + 1.0, (0.4, -0.3, 0.0)))
    assert phase == "TAKEOFF" and p == twin.reference(t0 + 1.0)
    assert p.pos_ned_m[2] < 0.05
    top = anchored.sample(0.0).pos_ned_m
    assert top == pytest.approx((0.4, -0.3, -0.95))
    # held at the top and settled there (low-passed, for settle_hold_s): the trajectory's
    # clock starts when the companion's own take-off phase would start it
    t, phase = t0 + 3.0, "TAKEOFF"
    while phase == "TAKEOFF":
        t += 0.004
        phase, p = ref.sample(at(t, top))
        twin.update(at(t, top))
        assert t < t0 + 6.0
    assert ref.trajectory_start_s == twin.trajectory_start_s
    assert t0 + 4.0 <= ref.trajectory_start_s < t0 + 4.5
    phase, p = ref.sample(at(ref.trajectory_start_s + 4.5, top))
    assert phase == "FLY" and p == anchored.sample(4.5)
    assert p.yaw_rad == pytest.approx(anchored.sample(4.5).yaw_rad)
    assert PositionReference(PositionFlightPlan(circle, 10.0, takeoff_height_m=0.0), 0, 0, 0, 0).sample(
        at(0.0, (0.0, 0.0, 0.0)))[0] == "FLY"
    with pytest.raises(ValueError, match="duration"):
        PositionFlightPlan(circle, 0.0)


# --- one implementation (companion.control.px4_loops): the batch's rows, the interpreted source --

def _inner_inputs(n_cycles, n, seed):
    """A random but flyable sequence: gyro, attitude, the three setpoint kinds, a few bad gyro
    samples and landed cycles, per vehicle."""
    rng = np.random.default_rng(seed)
    for k in range(n_cycles):
        gyro = rng.normal(size=(n, 3)) * 0.5
        gyro[rng.random(n) < 0.01, 1] = math.nan
        eul = rng.uniform(-0.5, 0.5, (n, 3))
        quat = np.array([euler_to_quat(*e) for e in eul])
        sp_q = np.array([euler_to_quat(*e) for e in rng.uniform(-0.6, 0.6, (n, 3))]) * rng.choice([1.0, 1.2], (n, 1))
        sp_r = np.concatenate([rng.normal(size=(n, 3)) * 3.0, np.zeros((n, 1))], axis=1)
        yield (k * 0.004, gyro, eul, quat, sp_q, sp_r, rng.uniform(-0.1, 1.1, n), rng.choice([0.0, 0.5], n),
               rng.random(n) < 0.05)


def _single_target(mode, sp_q, sp_r, thrust, ff):
    if mode == "attitude":
        return AttitudeTarget(q=tuple(sp_q), thrust_norm=float(thrust), yaw_rate_ff_rad_s=float(ff))
    if mode == "rates":
        return RatesTarget(tuple(sp_r[:3]), float(thrust))
    return ActuatorTarget(tuple(sp_r[:3] * 0.1), float(thrust))


@pytest.mark.parametrize("mode", ["attitude", "rates", "actuators"])
def test_row_i_of_the_batched_inner_loops_is_the_single_vehicle_run(f450, mode):
    from sim_bridge.px4_control import BatchedPx4InnerLoops

    gains = [Px4Gains(), Px4Gains(mc_airmode=1, thr_mdl_fac=0.3), Px4Gains(mc_airmode=2, mc_rollrate_p=0.2),
             Px4Gains(imu_gyro_cutoff=0.0, mc_yaw_weight=0.7)]
    n = len(gains)
    batch = BatchedPx4InnerLoops(f450, n, 250.0, gains)
    singles = [Px4InnerLoops(f450, 250.0, g) for g in gains]
    for t, gyro, eul, quat, sp_q, sp_r, thrust, ff, landed in _inner_inputs(300, n, 5):
        sp = sp_q if mode == "attitude" else (sp_r if mode == "rates" else sp_r * 0.1)
        u = batch.motor_commands(t, mode, gyro, sp, thrust, quat=quat, yaw_rate_ff_rad_s=ff, landed=landed)
        for i, one in enumerate(singles):
            meas = Measurement(t_s=t, euler_rad=tuple(eul[i]), gyro_frd_rad_s=tuple(gyro[i]),
                               pos_ned_m=(0.0, 0.0, -5.0), vel_ned_m_s=(0.0, 0.0, 0.0), quat=tuple(quat[i]))
            ui = one.motor_commands(_single_target(mode, sp_q[i], sp_r[i], thrust[i], ff[i]), meas, bool(landed[i]))
            assert tuple(u[i].tolist()) == ui, (t, i)
            assert np.array_equal(batch.state[i], one.state, equal_nan=True), (t, i)


def test_the_interpreted_inner_loops_are_the_compiled_ones(f450):
    """The same source run by CPython (companion.jit's "interpreted" backend) gives the same numbers."""
    for g in (Px4Gains(), Px4Gains(mc_airmode=2, thr_mdl_fac=0.4)):
        fast, slow = Px4InnerLoops(f450, 250.0, g), Px4InnerLoops(f450, 250.0, g, backend="interpreted")
        for j, (t, gyro, eul, quat, sp_q, sp_r, thrust, ff, landed) in enumerate(_inner_inputs(200, 1, 9)):
            mode = ("attitude", "rates", "actuators")[j % 3]
            sp = _single_target(mode, sp_q[0], sp_r[0], thrust[0], ff[0])
            meas = Measurement(t_s=t, euler_rad=tuple(eul[0]), gyro_frd_rad_s=tuple(gyro[0]),
                               pos_ned_m=(0.0, 0.0, -5.0), vel_ned_m_s=(0.0, 0.0, 0.0), quat=tuple(quat[0]))
            assert fast.motor_commands(sp, meas, bool(landed[0])) == tuple(
                float(v) for v in slow.motor_commands(sp, meas, bool(landed[0])))
            assert np.array_equal(fast.state, slow.state, equal_nan=True)
    rng = np.random.default_rng(4)
    mixers = Mixer(f450), Mixer(f450, backend="interpreted")
    rate = [RateController(backend=b) for b in ("compiled", "interpreted")]
    for _ in range(500):
        t, tq = rng.uniform(-0.2, 1.2), tuple(rng.normal(size=3))
        assert mixers[0].motor_commands(t, tq) == tuple(float(v) for v in mixers[1].motor_commands(t, tq))
        g, sp = tuple(rng.normal(size=3)), tuple(rng.normal(size=3) * 3.0)
        a, b = (rc.update(g, sp, 0.004) for rc in rate)
        assert a == tuple(float(v) for v in b) and np.array_equal(rate[0].state, rate[1].state)
    from sim_bridge.px4_control import Px4Allocator

    for airmode in (0, 1, 2):
        fast, slow = (Px4Allocator(mixers[0], airmode, 0.3, backend=b) for b in ("compiled", "interpreted"))
        for _ in range(300):
            t, tq = rng.uniform(-0.2, 1.2), tuple(rng.normal(size=3) * rng.choice([0.1, 1.0]))
            assert fast.allocate(t, tq) == slow.allocate(t, tq)
    att = [AttitudeController(Px4Gains(mc_yaw_weight=0.7), backend=b) for b in ("compiled", "interpreted")]
    for _ in range(300):
        q, qd = euler_to_quat(*rng.uniform(-3.0, 3.0, 3)), euler_to_quat(*rng.uniform(-3.0, 3.0, 3))
        assert att[0].update(q, qd, 0.3) == tuple(float(v) for v in att[1].update(q, qd, 0.3))


def test_batched_inner_loops_check_their_inputs(f450):
    from sim_bridge.px4_control import BatchedPx4InnerLoops

    batch = BatchedPx4InnerLoops(f450, 3)
    with pytest.raises(ValueError, match="gyro_frd_rad_s must be"):
        batch.motor_commands(0.0, "rates", np.zeros((2, 3)), np.zeros((3, 4)), np.full(3, 0.5))
    with pytest.raises(ValueError, match="2 gains for 3 vehicles"):
        BatchedPx4InnerLoops(f450, 3, gains=[None, None])
