"""A known system for the observer's tests and a stand-in data source for training: the
rotational rigid body of the vehicle alone (spec §2's I ω̇ = −ω × Iω + τ − c ω, torque
through the motors' first-order lag), flown by an attitude PD on a smooth random reference.

No translation and no rotor gyroscopic torque (the rotor speeds are not modelled here); the
rotors' acceleration reaction in yaw is kept in its form linearised about hover,
I_r/(τ_m·k_τ·2b·Ω_hover)·(τz_cmd − τz) (it is larger than the drag torque itself on the
F450). This is the observer's test bench, not the plant (that is sim_bridge.dynamics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frames import euler_rates, wrap_pi
from ..mixer import Mixer
from ..vehicle import VehicleParams


@dataclass
class Flight:
    """One row per control step (arrays of shape (n, 3) unless noted)."""

    t_s: np.ndarray            # (n,)
    euler_true: np.ndarray
    rates_true: np.ndarray
    euler_meas: np.ndarray
    gyro_meas: np.ndarray
    torque_cmd: np.ndarray     # the torque asked for over the step that starts at this row
    accel_true: np.ndarray     # ω̇ at this row's instant (the target Ĝ should give)


def rigid_body_accel(params: VehicleParams, w: np.ndarray, tau: np.ndarray, ext: np.ndarray | None = None) -> np.ndarray:
    i = np.asarray(params.inertia_kg_m2)
    c = np.asarray(params.rotational_damping_n_m_s)
    m = tau - np.cross(w, i * w) - c * w
    if ext is not None:
        m = m + ext
    return m / i


def simulate(params: VehicleParams, duration_s: float, seed: int, *, control_hz: float = 250.0,
             physics_hz: float = 1000.0, amp_rad: float = 0.25, yaw_amp_rad: float = 0.6,
             angle_noise_rad: float = 0.0, gyro_noise_rad_s: float = 0.0,
             ext_torque_nm: tuple[float, float, float] = (0.0, 0.0, 0.0),
             excitation: float = 0.15) -> Flight:
    """Fly the rotational body for ``duration_s``; seeded, deterministic."""
    rng = np.random.default_rng(seed)
    n_ctrl = int(round(duration_s * control_hz))
    sub = int(round(physics_hz / control_hz))
    dt = 1.0 / physics_hz
    # Reference: a few random sinusoids per axis (smooth, bounded).
    freqs = rng.uniform(0.1, 1.5, (3, 4))
    phases = rng.uniform(0, 2 * math.pi, (3, 4))
    amps = np.array([amp_rad, amp_rad, yaw_amp_rad])[:, None] * rng.uniform(0.3, 1.0, (3, 4)) / 2.0
    inertia = np.asarray(params.inertia_kg_m2)
    tmax = np.asarray(Mixer(params).torque_max_nm)
    lag = params.motor_time_constant_s
    ext = np.asarray(ext_torque_nm, dtype=float)
    kp, kd = 36.0, 10.0
    k_react = (params.rotor_inertia_kg_m2 / lag / (params.torque_to_thrust_m * 2.0 * params.thrust_coeff_n_s2
                                                   * params.hover_rotor_speed_rad_s)) if lag > 0 else 0.0
    react = np.array([0.0, 0.0, k_react])
    ang = np.zeros(3)
    w = np.zeros(3)
    tau_act = np.zeros(3)
    rows = {k: np.empty((n_ctrl, 3)) for k in ("et", "wt", "em", "gm", "tc", "at")}
    t_arr = np.empty(n_ctrl)
    exc = np.zeros(3)

    def deriv(a, wv, ta, tc):
        da = np.array(euler_rates(a[0], a[1], wv[0], wv[1], wv[2]))
        return da, rigid_body_accel(params, wv, ta + react * (tc - ta), ext)

    for k in range(n_ctrl):
        t = k / control_hz
        ref = (amps * np.sin(2 * math.pi * freqs * t + phases)).sum(axis=1)
        err = ref - ang
        err[2] = wrap_pi(err[2])
        # band-limited random excitation so the torque is not a function of the state alone
        exc += 0.05 * (rng.normal(0.0, 1.0, 3) - exc)
        tau_cmd = inertia * (kp * err - kd * w) + excitation * tmax * exc
        tau_cmd = np.clip(tau_cmd, -tmax, tmax)
        t_arr[k] = t
        rows["et"][k] = ang
        rows["wt"][k] = w
        rows["em"][k] = ang + rng.normal(0.0, angle_noise_rad, 3) if angle_noise_rad > 0 else ang
        rows["gm"][k] = w + rng.normal(0.0, gyro_noise_rad_s, 3) if gyro_noise_rad_s > 0 else w
        rows["at"][k] = rigid_body_accel(params, w, tau_act + react * (tau_cmd - tau_act), ext)
        rows["tc"][k] = tau_cmd
        for _ in range(sub):
            # RK4 over the rigid body; the motor lag (linear) advanced exactly alongside.
            a1, b1 = deriv(ang, w, tau_act, tau_cmd)
            a2, b2 = deriv(ang + 0.5 * dt * a1, w + 0.5 * dt * b1, tau_act, tau_cmd)
            a3, b3 = deriv(ang + 0.5 * dt * a2, w + 0.5 * dt * b2, tau_act, tau_cmd)
            a4, b4 = deriv(ang + dt * a3, w + dt * b3, tau_act, tau_cmd)
            ang = ang + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
            w = w + dt / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
            if lag > 0:
                tau_act = tau_act + (1.0 - math.exp(-dt / lag)) * (tau_cmd - tau_act)
            else:
                tau_act = tau_cmd
            ang[2] = wrap_pi(ang[2])
    return Flight(t_arr, rows["et"], rows["wt"], rows["em"], rows["gm"], rows["tc"], rows["at"])
