"""The test rig's plant (sim_bridge.rig): the pivot stays put, the tilt stays in the stand's
cone whatever is commanded, the joint's physics are the ones written down."""

from __future__ import annotations

import math

import pytest

from companion.config import ConfigError
from companion.vehicle import load_vehicle
from sim_bridge.rig import RigQuadrotor, load_rig, validate_rig


@pytest.fixture(scope="module")
def f450():
    return load_vehicle("f450")


def _com_to_pivot_err(plant) -> float:
    st = plant.state
    rig = plant.rig
    # pivot = CoM + l·R e_z
    from companion.frames import rotation_matrix
    rm = rotation_matrix(*st.euler_rad)
    l = rig.pivot_below_com_m
    pivot = [st.pos_ned_m[i] + l * rm[i][2] for i in range(3)]
    return max(abs(pivot[i] - rig.pivot_ned_m[i]) for i in range(3))


def test_the_pivot_is_fixed_and_the_tilt_stays_in_the_cone_whatever_is_commanded(f450):
    rig = load_rig("f450_stand")
    plant = RigQuadrotor(f450, rig, dt_s=0.001)
    worst_tilt = 0.0
    # full thrust on one side, then the other, then on a diagonal, then all off: the stop holds
    for cmd in ((1.0, 0.0, 1.0, 0.0), (0.0, 1.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0),
                (1.0, 1.0, 0.0, 0.0)):
        for _ in range(1500):
            plant.step(cmd)
            worst_tilt = max(worst_tilt, plant.tilt_rad())
            assert _com_to_pivot_err(plant) < 1e-9
    # docs/model.md: "the tilt overshoots the 30° cone by 1.5°" (the 50 Hz stop). The plant is
    # deterministic (no noise, fixed commands): measured 1.4848° on 2026-12-23, the same in 3
    # runs, so the bound is the quoted figure's printed precision (± 0.05°), not a spread; a
    # softer stop fails it (25 Hz: 3.04°, 10 Hz: 8.0°), a stiffer one too (100 Hz: 0.71°)
    overshoot_deg = math.degrees(worst_tilt - rig.tilt_max_rad)
    assert rig.stop_frequency_hz == 50.0 and abs(overshoot_deg - 1.5) <= 0.05, overshoot_deg


def test_top_heavy_vehicle_falls_over_as_an_inverted_pendulum_until_the_stop(f450):
    rig = load_rig("f450_stand")
    plant = RigQuadrotor(f450, rig, dt_s=0.001)
    plant.reset(euler_rad=(math.radians(1.0), 0.0, 0.0))
    plant.step((0.0,) * 4)
    # small-angle: I_p φ̈ ≈ m g l φ (friction aside): it tips away from level
    for _ in range(3000):
        plant.step((0.0,) * 4)
    assert plant.state.euler_rad[0] > math.radians(25.0)
    st = plant.state
    assert abs(st.pos_ned_m[2] - (rig.pivot_ned_m[2] - rig.pivot_below_com_m * math.cos(st.euler_rad[0]))) < 1e-9


def test_hover_thrust_on_the_stand_reads_one_g_up_on_the_accelerometer(f450):
    """Level and at rest on the stand the accelerometer reads −g on body z (the stand
    carries the weight), with or without thrust; the plant never reports ground contact."""
    plant = RigQuadrotor(f450, load_rig("f450_stand"), dt_s=0.001)
    for u in (0.0, 0.4):
        for _ in range(200):
            plant.step((u,) * 4)
        sf = plant.specific_force_frd_m_s2
        assert sf[2] == pytest.approx(-f450.gravity_m_s2, abs=1e-3) and abs(sf[0]) < 1e-6
        assert not plant.state.on_ground


def test_yaw_torque_spins_the_vehicle_against_the_joint_friction(f450):
    plant = RigQuadrotor(f450, load_rig("f450_stand"), dt_s=0.001)
    # PX4 Quad-X: motors 1, 2 spin one way, 3, 4 the other
    for _ in range(2000):
        plant.step((0.6, 0.6, 0.3, 0.3))
    r = plant.state.rates_frd_rad_s[2]
    assert abs(r) > 0.5 and abs(plant.state.euler_rad[0]) < math.radians(1.0)


def test_the_interpreted_rig_is_the_compiled_rig_to_the_bit(f450):
    """The stand's branch of the plant kernel run by CPython (companion.jit "interpreted"):
    the same numbers as compiled, through the tilt stop, in wind."""
    runs = []
    for backend in ("compiled", "interpreted"):
        plant = RigQuadrotor(f450, load_rig("f450_stand"), dt_s=0.001, backend=backend)
        rows = []
        for k in range(600):
            u = (0.6, 0.2, 0.6, 0.2) if k < 300 else (0.2, 0.6, 0.3, 0.5)
            st = plant.step(u, (2.0, 1.0, 0.0))
            rows.append((st, plant.specific_force_frd_m_s2, plant.tilt_rad()))
        runs.append(rows)
    assert runs[0] == runs[1]
    assert max(r[2] for r in runs[0]) > plant.rig.tilt_max_rad       # the stop was hit


@pytest.mark.parametrize("change, key", [
    ({"tilt_max_deg": 95.0}, "tilt_max_deg"),
    ({"pivot_ned_m": [0.0, 0.0, 0.1]}, "pivot_ned_m"),
    ({"friction": 1.0}, "friction"),
])
def test_bad_rig_files_name_the_key(tmp_path, change, key):
    with pytest.raises(ConfigError) as e:
        validate_rig({"pivot_ned_m": [0.0, 0.0, -1.0], **change}, tmp_path / "r.yaml")
    assert key in str(e.value)


def test_the_simulated_vehicle_on_the_stand_flies_attitude_setpoints_through_the_px4_loops():
    """SimulatedVehicle(rig=...) (what the bridge steps): a 10° roll command through the
    emulated PX4 attitude loop tilts the vehicle on the stand; the pivot never moves."""
    from companion.frames import euler_to_quat
    from companion.messages import AttitudeTarget
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulation import SimulatedVehicle

    rig = load_rig("f450_stand")
    sim = SimulatedVehicle(load_scenario("hover"), rig=rig)
    sp = AttitudeTarget(q=euler_to_quat(math.radians(10.0), 0.0, 0.0), thrust_norm=0.3)
    for _ in range(500):                       # 2 s at 250 Hz
        sim.advance(sp)
        assert _com_to_pivot_err(sim.plant) < 1e-9
    assert sim.state.euler_rad[0] == pytest.approx(math.radians(10.0), abs=math.radians(2.0))
