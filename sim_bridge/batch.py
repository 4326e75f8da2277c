"""A batched simulator: N simulated F450s stepped at once, vectorised with numpy.

The same plant, wind, noise and controller maths as the single-vehicle simulation
(:class:`sim_bridge.dynamics.Quadrotor`, :class:`sim_bridge.wind.Wind`,
:class:`sim_bridge.sensors.Sensors`, :class:`sim_bridge.simulation.SimulatedVehicle`,
:func:`sim_bridge.runner.run_closed_loop` with the NDI-FTSMC), so that a tuning trial flies
all its scenarios, seeds and gain sets in one batch:

    sim = BatchedSimulation([load_scenario("nominal"), load_scenario("case_c").with_seed(7)],
                            gains=["default", "paper"])          # on the measurements
    result = sim.run()            # result.mse_true_ned_m2: (N, 3), one row per vehicle
    BatchedSimulation(scenarios, "default", observer="mlnn").run()   # the paper's scheme

Every vehicle has its own plant parameters (Cases A–C perturb them), its own wind (mean,
direction, Dryden gusts) and sensor noise, each from that scenario's own seeded streams, so
vehicle i of the batch flies the flight that ``run_closed_loop(scenarios[i], ...)`` flies,
to rounding (tests/test_batched_sim.py states the tolerances and why).

Included: the rigid body with rotors, gyroscopic and motor-reaction torques, drag in the
wind, rotational damping, the motors' first-order lag solved exactly over a step, the
inelastic ground (lift-off test, friction and levelling on the ground, touchdown), the RK4
integrator, the flip/non-finite check (the vehicle is stopped and reported), the mean wind
and the Dryden gusts (exact discretisation, per-vehicle random streams), the sensor noise
(per-vehicle streams), the NDI-FTSMC in ``actuators`` mode with per-vehicle gains and the
mixer's desaturation (what the emulated PX4 does with an ActuatorTarget), on the batched
MLNN / single-layer observer (``observer="mlnn"``/``"slnn"``, each vehicle adapting its own
network, companion.estimation.observer_batch) or on the measured attitude and gyro
(``observer="none"``, the default: ``NdiFtsmc(observer=None)``).

Not included (docs/performance.md, "Batched simulator"): the ``attitude``/``rates``
output modes (PX4's attitude/rate loops), the take-off phase (companion.takeoff: flights
start on the ground with the trajectory's clock running, or airborne as the paper's set-up),
the runner's fallback setpoint (a vehicle with a non-finite command is stopped and reported),
external forces and torques, the Euler integrator, the test rig, inner loops faster than the
control rate, flight logs.

State layout: ``x`` is (12, N): rows n, e, d, v_n, v_e, v_d, φ, θ, ψ, p, q, r (SI, NED/FRD);
``omega`` (4, N) the rotor speeds [rad/s] in PX4's order. Rows are contiguous, so each
operation of the derivative is one numpy call over the whole batch.

The plant's step has two implementations with the same numbers: numpy array operations,
and one compiled loop over the vehicles (sim_bridge/batch_numba.py, numba; the default where
numba is installed, a core dependency; ~2.3× faster at N = 1024). Measured speed and
agreement: docs/performance.md, "Batched simulator".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from companion.control.gains import Gains, load_gains
from companion.control.ndi_ftsmc_batch import BatchedNdiFtsmc
from companion.estimation import build_observer
from companion.estimation.observer_batch import BatchedNNObserver
from companion.analysis.metrics import wrap as wrap_angle
from companion.messages import Measurement
from companion.mixer import ROTOR_SPIN, Mixer
from companion.takeoff import Takeoff, TakeoffSettings
from companion.trajectories import Anchor, AnchoredTrajectory
from companion.vehicle import VehicleParams

from .dynamics import GROUND_FRICTION_TIME_S, GROUND_LEVEL_TIME_S, THETA_LIMIT_RAD
from .sensors import _CHANNELS as NOISE_CHANNELS
from .sensors import NOISE_SCHEMA
from .simulation import integer_ratio
from .wind import FT_PER_M, M_PER_FT, WIND_SCHEMA, DrydenGust

_PI = math.pi
#: sampled trajectories (BatchedSimulation._trajectory_table), per process
_TRAJECTORY_TABLES: dict = {}
_TWO_PI = 2.0 * math.pi
_SQRT3 = math.sqrt(3.0)


def numba_available() -> bool:
    """Is the compiled backend (sim_bridge.batch_numba) installed? (numba, a core dependency)"""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _per_vehicle(params: Sequence[VehicleParams], name: str) -> np.ndarray:
    return np.array([float(getattr(p, name)) for p in params])


def _per_vehicle_vec(params: Sequence[VehicleParams], name: str) -> np.ndarray:
    """(3, N): one row per axis, so that it lines up with the state's rows."""
    return np.array([getattr(p, name) for p in params], dtype=float).T.copy()


class BatchedQuadrotor:
    """N of :class:`sim_bridge.dynamics.Quadrotor` (RK4) in arrays; per-vehicle parameters.

    :meth:`set_commands` takes the motor commands (4, N) held from then on (the emulated
    PX4's output, held between inner-loop instants); :meth:`step` advances ``dt_s`` in the
    given wind (3, N). The floating-point operations per vehicle are those of
    ``Quadrotor._rk4_inline`` in the same order; only the transcendental functions are
    numpy's (SIMD) instead of libm's, a few ulp apart at most.
    """

    def __init__(self, params: Sequence[VehicleParams], dt_s: float = 0.001,
                 pos_ned_m: np.ndarray | Sequence[Sequence[float]] | None = None,
                 yaw_rad: np.ndarray | Sequence[float] | float = 0.0,
                 ground: bool | Sequence[bool] = True, rotor_reaction_torque: bool = True,
                 trig: str = "numpy", backend: str = "auto"):
        """``backend``: "numba" (one compiled loop over the vehicles, sim_bridge.batch_numba;
        numba is a core dependency), "numpy" (array operations), or "auto" (numba where it is
        installed). ``trig`` (numpy backend): who computes the sin/cos of the attitude, half
        of the numpy derivative's cost: "numpy" (libm's, the scalar plant's numbers) or
        "torch" (its vectorised SLEEF kernels, within 1 ulp of libm, ~2× faster on (3, N))."""
        params = list(params)
        if backend not in ("auto", "numpy", "numba"):
            raise ValueError(f"backend must be auto, numpy or numba, got {backend!r}")
        if backend == "auto":
            backend = "numba" if numba_available() else "numpy"
        self.backend = backend
        if backend == "numba":
            # the optional accelerator, imported only when asked for
            from . import batch_numba

            self._kernel = batch_numba.step_batch
        if trig not in ("numpy", "torch"):
            raise ValueError(f"trig must be numpy or torch, got {trig!r}")
        self.trig = trig
        if trig == "torch":
            # optional: only this accelerator needs torch
            import torch

            self._torch = torch
            self._sin_t = torch.empty((3, len(params)), dtype=torch.float64)
            self._cos_t = torch.empty((3, len(params)), dtype=torch.float64)
            self._sin_np = self._sin_t.numpy()
            self._cos_np = self._cos_t.numpy()
        n = len(params)
        if n < 1:
            raise ValueError("a batch needs at least one vehicle")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= 0.05):
            raise ValueError(f"dt_s must be in (0, 0.05] s, got {dt_s!r}")
        self.n = n
        self.params = params
        self.dt_s = float(dt_s)
        self.ground = np.broadcast_to(np.asarray(ground, dtype=bool), (n,)).copy()
        m = _per_vehicle(params, "mass_kg")
        self._m = m
        self._inv_m = 1.0 / m
        self._g = _per_vehicle(params, "gravity_m_s2")
        inertia = _per_vehicle_vec(params, "inertia_kg_m2")
        self._ix, self._iy, self._iz = inertia
        # (iy − iz) etc. as the scalar derivative forms them (the same value, computed once)
        self._iyz, self._izx, self._ixy = self._iy - self._iz, self._iz - self._ix, self._ix - self._iy
        self._ir = _per_vehicle(params, "rotor_inertia_kg_m2")
        self._c1 = _per_vehicle_vec(params, "drag_linear_n_s_m")
        self._c2 = _per_vehicle_vec(params, "drag_quadratic_n_s2_m2")
        self._cr = _per_vehicle_vec(params, "rotational_damping_n_m_s")
        # allocation × b per vehicle, (4 wrench rows, 4 rotors, N), as Quadrotor._alloc
        self._alloc = np.stack([p.thrust_coeff_n_s2 * Mixer(p).A for p in params], axis=2)
        self._spin = np.array(ROTOR_SPIN, dtype=float)[:, None]
        self._spin_flat = np.array(ROTOR_SPIN, dtype=float)
        tau = _per_vehicle(params, "motor_time_constant_s")
        self._lag = tau > 0.0
        self._all_lag = bool(self._lag.all())
        # the lag's factors with math.exp, as the scalar plant forms them (numpy's exp may differ by an ulp)
        self._e_half = np.array([math.exp(-0.5 * self.dt_s / t) if t > 0.0 else 0.0 for t in tau])
        self._e_full = np.array([math.exp(-self.dt_s / t) if t > 0.0 else 0.0 for t in tau])
        # −ḣ: the motors' reaction while they accelerate the rotors (I_r/τ_m), 0 without a lag
        self._k_react = np.array([ir / t if (t > 0.0 and rotor_reaction_torque) else 0.0
                                  for ir, t in zip(self._ir, tau)])
        self._inertia = np.stack((self._ix, self._iy, self._iz))
        self._w_min = _per_vehicle(params, "rotor_speed_min_rad_s")
        self._w_max = _per_vehicle(params, "rotor_speed_max_rad_s")
        self._fric = math.exp(-self.dt_s / GROUND_FRICTION_TIME_S)
        self._level = math.exp(-self.dt_s / GROUND_LEVEL_TIME_S)
        self.reset(np.zeros((n, 3)) if pos_ned_m is None else pos_ned_m, yaw_rad)

    def reset(self, pos_ned_m, yaw_rad) -> None:
        """As ``Quadrotor.reset(pos, yaw)``: at rest, level; on the ground (rotors stopped) where
        the vehicle has a ground and down ≥ 0, else in the air with the rotors at hover speed."""
        n = self.n
        pos = np.array(pos_ned_m, dtype=float).reshape(n, 3)
        yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,))
        self.t_s = 0.0
        self.steps = 0
        on_ground = self.ground & (pos[:, 2] >= 0.0)
        x = np.zeros((12, n))
        x[0], x[1] = pos[:, 0], pos[:, 1]
        x[2] = np.where(on_ground, 0.0, pos[:, 2])
        x[8] = np.where((yaw >= -_PI) & (yaw < _PI), yaw, (yaw + _PI) % _TWO_PI - _PI)
        self.x = x
        hover = np.array([p.hover_rotor_speed_rad_s for p in self.params])
        w0 = np.minimum(np.maximum(np.where(on_ground, 0.0, hover), self._w_min), self._w_max)
        self.omega = np.tile(w0, (4, 1))
        self.omega_cmd = self.omega.copy()
        self.u = np.zeros((4, n))
        self.on_ground = on_ground
        #: False once a vehicle has flipped past 89° pitch or gone non-finite (then frozen)
        self.alive = np.ones(n, dtype=bool)
        self.diverged_at_s = np.full(n, np.nan)
        self.bad_commands = np.zeros(n, dtype=int)
        self._rt_end = None

    # ------------------------------------------------------------------------------
    def set_commands(self, u: np.ndarray) -> None:
        """Motor commands u_i ∈ [0, 1], (4, N) in PX4's order, held over the following steps;
        a non-finite command is rejected and the previous one held (counted), as the scalar plant."""
        ut = np.asarray(u, dtype=float)
        good = np.isfinite(ut)
        self.bad_commands += (~good).sum(axis=0)
        self.u = np.where(good, ut, self.u)
        # params.rotor_speed_from_command: Ω_max √clip(u, 0, 1), not below Ω_min
        self.omega_cmd = np.maximum(self._w_min, self._w_max * np.sqrt(np.clip(self.u, 0.0, 1.0)))
        self._rt_end = None   # new targets: the last step's end terms no longer apply

    def _rotor_terms(self, w: np.ndarray):
        """(T, τx, τy, τz − ḣ, h) from the rotor speeds (..., 4, N) and the held targets, each
        (..., N): several stages' speeds stacked on a leading axis cost one set of calls."""
        s = w * w
        pw = self._alloc * s[..., None, :, :]
        wrench = pw[..., 0, :] + pw[..., 1, :] + pw[..., 2, :] + pw[..., 3, :]
        sw = self._spin * w
        h = self._ir * (sw[..., 0, :] + sw[..., 1, :] + sw[..., 2, :] + sw[..., 3, :])
        dw = self._spin * (self.omega_cmd - w)
        tz = wrench[..., 3, :] - self._k_react * (dw[..., 0, :] + dw[..., 1, :] + dw[..., 2, :] + dw[..., 3, :])
        return wrench[..., 0, :], wrench[..., 1, :], wrench[..., 2, :], tz, h

    def _deriv(self, x: np.ndarray, rt, wind: np.ndarray) -> np.ndarray:
        """The state derivative (12, N), ``Quadrotor._deriv``'s operations row by row."""
        thrust, tx, ty, tz, h = rt
        k = np.empty_like(x)
        k[0:3] = x[3:6]
        if self.trig == "torch":
            ang = self._torch.from_numpy(x[6:9])
            self._torch.sin(ang, out=self._sin_t)
            self._torch.cos(ang, out=self._cos_t)
            sn, cs = self._sin_np, self._cos_np
        else:
            sn = np.sin(x[6:9])
            cs = np.cos(x[6:9])
        sf, st, sp = sn
        cf, ct, cp = cs
        cfst = cf * st
        r3 = np.stack((cfst * cp + sf * sp, cfst * sp - sf * cp, cf * ct))
        a = x[3:6] - wind
        dv = k[3:6]
        np.multiply(-thrust, r3, out=dv)
        dv -= (self._c1 + self._c2 * np.abs(a)) * a
        dv *= self._inv_m
        dv[2] += self._g
        p, q, r = x[9], x[10], x[11]
        qs = q * sf + r * cf
        k[6] = p + st / ct * qs
        k[7] = q * cf - r * sf
        k[8] = qs / ct
        cr = self._cr
        k[9] = (self._iyz * q * r - q * h + tx - cr[0] * p) / self._ix
        k[10] = (self._izx * r * p + p * h + ty - cr[1] * q) / self._iy
        k[11] = (self._ixy * p * q + tz - cr[2] * r) / self._iz
        return k

    def step(self, wind_ned_m_s: np.ndarray) -> None:
        """Advance ``dt_s`` in the wind (3, N) [m/s], the held commands."""
        if self.backend == "numba":
            self._step_numba(wind_ned_m_s)
            return
        dt = self.dt_s
        w0 = self.omega
        wc = self.omega_cmd
        # the motors' exact lag at the RK4 stage times h/2 and h (none: the rotors jump)
        d = w0 - wc
        w_stages = np.empty((2,) + w0.shape)
        np.add(wc, d * self._e_half, out=w_stages[0])
        np.add(wc, d * self._e_full, out=w_stages[1])
        if self._all_lag:
            w_start = w0
        else:
            lag = self._lag
            w_stages = np.where(lag, w_stages, wc)
            w_start = np.where(lag, w0, wc)
        w_end = w_stages[1]
        rt0 = self._rt_end if self._rt_end is not None else self._rotor_terms(w_start)
        rts = self._rotor_terms(w_stages)
        rth = tuple(v[0] for v in rts)
        rt1 = tuple(v[1] for v in rts)
        x0 = self.x
        hh = 0.5 * dt
        k1 = self._deriv(x0, rt0, wind_ned_m_s)
        k2 = self._deriv(x0 + hh * k1, rth, wind_ned_m_s)
        k3 = self._deriv(x0 + hh * k2, rth, wind_ned_m_s)
        k4 = self._deriv(x0 + dt * k3, rt1, wind_ned_m_s)
        x = x0 + dt / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        og = self.on_ground
        if og.any():
            hold = og & ~self._lifts_off(x0, rt0[0], wind_ned_m_s)
            if hold.any():
                x = np.where(hold, self._ground_hold(x0), x)
            flying = ~hold
        else:
            flying = None
        gr = self.ground
        if gr.any():
            # touchdown: inelastic, the legs take the vertical speed; no bounce
            td = gr & (x[2] >= 0.0)
            if flying is not None:
                td &= flying
            if td.any():
                x[2] = np.where(td, 0.0, x[2])
                x[5] = np.where(td & (x[5] > 0.0), 0.0, x[5])
            self.on_ground = (og & ~flying) | td if flying is not None else td
        psi = x[8]
        out = ~((psi >= -_PI) & (psi < _PI))   # wrap only when needed, as the scalar plant
        if out.any():
            x[8] = np.where(out, (psi + _PI) % _TWO_PI - _PI, psi)
        # flip past 89° pitch or non-finite: stop that vehicle there (the scalar plant raises)
        bad = ~np.isfinite(x.sum(axis=0)) | (np.abs(x[7]) > THETA_LIMIT_RAD)
        if bad.any() or not self.alive.all():
            newly = bad & self.alive
            self.diverged_at_s[newly] = (self.steps + 1) * dt
            self.alive &= ~bad
            x = np.where(self.alive, x, x0)
            w_end = np.where(self.alive, w_end, w0)
        self.x = x
        self.omega = w_end
        self._rt_end = rt1
        self.steps += 1
        self.t_s = self.steps * dt

    def _step_numba(self, wind: np.ndarray) -> None:
        newly = np.zeros(self.n, dtype=bool)
        self._kernel(self.x, self.omega, self.omega_cmd, self.on_ground, self.alive, self.ground,
                     np.ascontiguousarray(wind, dtype=float), self._alloc, self._spin_flat, self._ir,
                     self._k_react, self._lag, self._e_half, self._e_full, self._inv_m, self._m, self._g, self._c1,
                     self._c2, self._inertia, self._cr, self.dt_s, self._fric, self._level, THETA_LIMIT_RAD, newly)
        self.steps += 1
        self.t_s = self.steps * self.dt_s
        if newly.any():
            self.diverged_at_s[newly] = self.t_s

    def _lifts_off(self, x: np.ndarray, thrust: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """On the ground: does the net vertical force point up? (``Quadrotor._lifts_off``)"""
        ad = x[5] - wind[2]
        fd = -thrust * np.cos(x[6]) * np.cos(x[7]) - (self._c1[2] + self._c2[2] * np.abs(ad)) * ad
        return self._g * self._m + fd < 0.0

    def _ground_hold(self, x0: np.ndarray) -> np.ndarray:
        """Resting on the ground (``Quadrotor._ground_hold``) for every vehicle; the caller
        keeps it where it applies."""
        f, lv, dt = self._fric, self._level, self.dt_s
        x = x0.copy()
        x[2] = 0.0
        x[5] = 0.0
        x[0] = x0[0] + x0[3] * dt
        x[1] = x0[1] + x0[4] * dt
        x[3] *= f
        x[4] *= f
        x[6] *= lv
        x[7] *= lv
        x[9:12] *= f
        return x


class _BlockNormals:
    """Standard normals for a group of vehicles, each from its own Generator, drawn in blocks
    in the order ``wind._BlockNormal`` / ``Sensors._n`` draw them: every vehicle of the group
    takes the same count per call, so one shared index gives each vehicle its own stream. The
    block size does not change the numbers (numpy's Generator gives the same sequence however
    it is cut); a smaller block than the scalar code's keeps the memory at N × block floats."""

    def __init__(self, rngs: Sequence[np.random.Generator], block: int):
        self._rngs = list(rngs)
        self._block = block
        self._buf = np.empty((0, len(self._rngs)))
        self._i = 0

    def take(self, count: int) -> np.ndarray:
        """(count, vehicles): the next ``count`` numbers of each vehicle's stream, one row per
        draw (rows contiguous: each draw is then one cheap operation over the group)."""
        out = []
        need = count
        while need > 0:
            if self._i >= self._buf.shape[0]:
                self._buf = np.stack([g.standard_normal(self._block) for g in self._rngs], axis=1)
                self._i = 0
            k = min(need, self._buf.shape[0] - self._i)
            out.append(self._buf[self._i:self._i + k])
            self._i += k
            need -= k
        return out[0] if len(out) == 1 else np.concatenate(out, axis=0)


class BatchedWind:
    """N of :class:`sim_bridge.wind.Wind`: each vehicle's mean wind and (if its scenario has
    them) Dryden gusts, from its own ``wind`` stream; sampled at every physics step."""

    def __init__(self, configs: Sequence[dict], rngs: Sequence[np.random.Generator | None]):
        cfgs = [WIND_SCHEMA.validate(c or {}, None, "wind.") for c in configs]
        n = len(cfgs)
        self.n = n
        u = np.array([c["mean_speed_m_s"] for c in cfgs])
        chi = np.radians([c["direction_from_deg"] for c in cfgs]) + math.pi
        # mean-wind axes as Wind builds them: x_w along the flow, y_w to its right
        self._xw = np.stack((np.cos(chi), np.sin(chi)))
        self._yw = np.stack((-np.sin(chi), np.cos(chi)))
        self.mean_ned_m_s = np.stack((u * self._xw[0], u * self._xw[1], np.zeros(n)))
        self._gust_idx = np.array([i for i, c in enumerate(cfgs) if c["gusts"]], dtype=int)
        # every vehicle gusty (a batch of one disturbed scenario's seeds): a slice, not a gather
        self._gusty = slice(None) if self._gust_idx.size == n else self._gust_idx
        self.value = self.mean_ned_m_s.copy()
        self._t_last: float | None = None
        if self._gust_idx.size == 0:
            return
        gusty = [cfgs[i] for i in self._gust_idx]
        rates = {c["update_rate_hz"] for c in gusty}
        if len(rates) != 1:
            raise ValueError(f"the batch's gusts must share one update rate, got {sorted(rates)} Hz")
        self.update_period_s = 1.0 / rates.pop()
        if any(rngs[i] is None for i in self._gust_idx):
            raise ValueError("gusts need a seeded rng")
        self._w20 = np.array([c["mean_speed_m_s"] if c["w20_m_s"] is None else c["w20_m_s"] for c in gusty])
        self._min_alt_ft = np.array([c["min_altitude_ft"] for c in gusty])
        self._min_v = np.array([c["min_airspeed_m_s"] for c in gusty])
        self._noise = _BlockNormals([rngs[i] for i in self._gust_idx], 1024)
        # the filters' stationary start, in DrydenGust's draw order: x_u, then x_v, x_w (2 each)
        z = self._noise.take(5)
        p11, p12, p22 = DrydenGust._P11, DrydenGust._P12, DrydenGust._P22
        l11 = math.sqrt(p11)
        l21 = p12 / l11
        l22 = math.sqrt(p22 - l21 * l21)
        self._xu = z[0].copy()
        self._xv = np.stack((l11 * z[1], l21 * z[1] + l22 * z[2]))
        self._xww = np.stack((l11 * z[3], l21 * z[3] + l22 * z[4]))

    @staticmethod
    def _step2(x: np.ndarray, tau: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``DrydenGust._step2`` for the group: exact transition over Δt = τ T plus noise."""
        e = np.exp(-tau)
        e2 = e * e
        p11, p12, p22 = DrydenGust._P11, DrydenGust._P12, DrydenGust._P22
        x0, x1 = x
        n0 = e * x0
        n1 = e * (tau * x0 + x1)
        q11 = -p11 * np.expm1(-2.0 * tau)
        q12 = p12 - e2 * (tau * p11 + p12)
        q22 = p22 - e2 * (tau * tau * p11 + 2.0 * tau * p12 + p22)
        l11 = np.sqrt(np.maximum(q11, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            l21 = np.where(l11 > 0.0, q12 / l11, 0.0)
        l22 = np.sqrt(np.maximum(q22 - l21 * l21, 0.0))
        return np.stack((n0 + l11 * a, n1 + (l21 * a + l22 * b)))

    def _update(self, dt_s: float, height_m: np.ndarray, airspeed_m_s: np.ndarray) -> None:
        h_ft = np.minimum(1000.0, np.maximum(self._min_alt_ft, height_m * FT_PER_M))
        v = np.where(np.isfinite(airspeed_m_s), airspeed_m_s, 0.0)
        v = np.maximum(self._min_v, v)
        sw = 0.1 * self._w20
        su = sw / (0.177 + 0.000823 * h_ft) ** 0.4
        lu = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * M_PER_FT
        lw = h_ft * M_PER_FT
        if dt_s > 0.0:
            z = self._noise.take(5)
            a = np.exp(-v * dt_s / lu)
            self._xu = a * self._xu + np.sqrt(-np.expm1(-2.0 * v * dt_s / lu)) * z[0]
            self._xv = self._step2(self._xv, v * dt_s / lu, z[1], z[2])
            self._xww = self._step2(self._xww, v * dt_s / lw, z[3], z[4])
        gu = su * self._xu
        gv = su * (_SQRT3 * self._xv[0] + (1.0 - _SQRT3) * self._xv[1])
        gw = sw * (_SQRT3 * self._xww[0] + (1.0 - _SQRT3) * self._xww[1])
        i = self._gusty
        m = self.mean_ned_m_s
        xw, yw = self._xw[:, i], self._yw[:, i]
        self.value[0, i] = m[0, i] + gu * xw[0] + gv * yw[0]
        self.value[1, i] = m[1, i] + gu * xw[1] + gv * yw[1]
        self.value[2, i] = gw

    def sample(self, t_s: float, x: np.ndarray) -> np.ndarray:
        """The wind (3, N) [m/s NED] at ``t_s`` where the vehicles (state ``x``, (12, N)) are,
        their airspeed taken against the previous sample, as SimulatedVehicle does."""
        if self._gust_idx.size == 0:
            return self.value
        if self._t_last is None:
            dt = 0.0
        elif t_s - self._t_last >= self.update_period_s - 1e-9:
            dt = t_s - self._t_last
        else:
            return self.value
        i = self._gusty
        a = x[3:6, i] - self.value[:, i]
        airspeed = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        self._update(dt, -x[2, i], airspeed)
        self._t_last = t_s
        return self.value


class BatchedSensors:
    """N of :class:`sim_bridge.sensors.Sensors`: the true state plus each vehicle's noise from
    its own ``sensors`` stream. Vehicles are grouped by which axes are noisy (the draws per
    measurement), one block stream per group."""

    #: the order Sensors.measure draws in, and the state rows each channel reads
    _ORDER = (("attitude_variance_rad2", 6), ("gyro_variance_rad2_s2", 9), ("position_variance_m2", 0),
              ("velocity_variance_m2_s2", 3), ("accel_variance_m2_s4", None))

    def __init__(self, configs: Sequence[dict], rngs: Sequence[np.random.Generator | None]):
        cfgs = [NOISE_SCHEMA.validate(c or {}, None, "noise.") for c in configs]
        self.n = len(cfgs)
        groups: dict[tuple, list[int]] = {}
        for i, c in enumerate(cfgs):
            key = tuple(v > 0.0 for ch in NOISE_CHANNELS for v in c[ch])
            if any(key):
                groups.setdefault(key, []).append(i)
        self._groups = []
        for key, idx in groups.items():
            if any(rngs[i] is None for i in idx):
                raise ValueError("sensor noise needs a seeded rng")
            std = {ch: np.sqrt(np.array([cfgs[i][ch] for i in idx], dtype=float)) for ch in NOISE_CHANNELS}
            self._groups.append((np.array(idx), std, _BlockNormals([rngs[i] for i in idx], 1024)))

    def measure(self, x: np.ndarray) -> np.ndarray:
        """The measured (position, velocity, Euler angles, gyro) as (12, N), rows as the state.
        The accelerometer's numbers are drawn (to keep each stream in step) but not returned:
        the NDI-FTSMC does not read it."""
        meas = x.copy()
        for idx, std, normals in self._groups:
            draws = []
            for ch, _row in self._ORDER:
                for ax in range(3):
                    if std[ch][0, ax] > 0.0:     # the group shares which axes are noisy
                        draws.append((ch, ax))
            z = normals.take(len(draws))
            for j, (ch, ax) in enumerate(draws):
                row = dict(self._ORDER)[ch]
                if row is not None:
                    meas[row + ax, idx] = x[row + ax, idx] + std[ch][:, ax] * z[j]
            phi, psi = meas[6, idx], meas[8, idx]
            # as Sensors.measure: wrap roll and yaw only if either left [−π, π]
            wrap = (np.abs(phi) > _PI) | (np.abs(psi) > _PI)
            if wrap.any():
                meas[6, idx] = np.where(wrap, (phi + _PI) % _TWO_PI - _PI, phi)
                meas[8, idx] = np.where(wrap, (psi + _PI) % _TWO_PI - _PI, psi)
        return meas


@dataclass
class BatchResult:
    """What a batched flight gives back, one row per vehicle."""

    #: true-state MSE of the position against the reference over the flight, per NED axis [m²] (N, 3)
    mse_true_ned_m2: np.ndarray
    #: the true state at the end (12, N) and the rotor speeds (4, N)
    final_state: np.ndarray
    final_rotor_speeds_rad_s: np.ndarray
    #: False where the plant flipped or went non-finite, or the controller's command was not
    #: finite (the vehicle was stopped there: its MSE covers the flight up to that instant)
    ok: np.ndarray
    #: when a vehicle was stopped [s] (NaN: flew the whole flight)
    stopped_at_s: np.ndarray
    cycles: int
    physics_steps: int
    #: the true state at every control instant (cycles, 12, N), if recorded
    states: np.ndarray | None = None
    times_s: np.ndarray | None = None
    #: with an observer: per vehicle the control cycle at which its health monitor tripped
    #: (None: healthy throughout); the vehicle flew on the fallback estimator from there
    observer_trip_cycle: list | None = None
    # --- what the tuner's objective needs (sim_bridge.tuning.score_batch), over each
    # vehicle's scored window: the trajectory (after its take-off phase, if flown with one),
    # the rows a single-vehicle run would log, up to the vehicle's stop --------------------
    #: true-state attitude MSE against the commanded attitude (φ_d, θ_d, the reference ψ), (N, 3) [rad²]
    mse_true_att_rad2: np.ndarray | None = None
    #: mean |τ|² of the torque the rotors produce [N² m²] (N,)
    effort_n2m2: np.ndarray | None = None
    #: fraction of the window with the controller's tilt, thrust or torque limit active (N,)
    saturation_fraction: np.ndarray | None = None
    #: the vehicle stood on the ground at some instant of the window (N,)
    touched_ground: np.ndarray | None = None
    #: control cycles in the window (N,); a flight that went the whole way has the duration's
    window_cycles: np.ndarray | None = None
    #: when the trajectory's clock started [s] (0 without a take-off phase; NaN: the
    #: take-off phase never ended), and whether the take-off phase timed out (N,)
    trajectory_start_s: np.ndarray | None = None
    takeoff_timed_out: np.ndarray | None = None

    @property
    def mse_true_paper(self) -> np.ndarray:
        """The same MSE in the paper's axes (x east, y north, z up), (N, 3), as mse_table's."""
        return self.mse_true_ned_m2[:, [1, 0, 2]]


class BatchedSimulation:
    """N closed-loop flights (scenario + NDI-FTSMC gains per vehicle) in one batch, as
    ``run_closed_loop(scenario_i, NdiFtsmc(nominal, gains_i, "actuators", observer=None))``.

    The vehicles share the clock: the scenarios must agree on the physics and control rates,
    duration, start (ground or airborne) and nominal vehicle (the controllers' model); they
    may differ in everything else (seed, parameter variation, wind, gusts, noise, trajectory,
    start point).
    """

    def __init__(self, scenarios: Sequence, gains: Gains | str | Sequence[Gains | str] | None = None,
                 vehicle: VehicleParams | None = None, trig: str = "numpy", backend: str = "auto",
                 observer: str = "none", takeoff: TakeoffSettings | None = None):
        """``gains``: one gain set (name, path or :class:`Gains`) for all, or one per scenario.
        ``vehicle``: the controllers' nominal vehicle (default the scenarios'). ``trig``,
        ``backend``: the plant's, see :class:`BatchedQuadrotor`. ``observer``: "none" (the
        controller flies on the measured attitude and gyro, ``NdiFtsmc(observer=None)``),
        "mlnn" (the paper's scheme, ``make_ndi_ftsmc(..., variant="mlnn")``: the gains file's
        observer section and model) or "slnn" (the single-layer network). ``takeoff``: the
        take-off phase first, as ``run_closed_loop(..., takeoff=)`` flies it (each vehicle its
        own companion.takeoff.Takeoff, the scalar code itself: its phase ends at its own
        instant, and its trajectory's clock starts there; a ground start only)."""
        scenarios = list(scenarios)
        if not scenarios:
            raise ValueError("a batch needs at least one scenario")
        s0 = scenarios[0]
        for name in ("physics_rate_hz", "control_rate_hz", "duration_s", "start", "integrator"):
            vals = {getattr(s, name) for s in scenarios}
            if len(vals) != 1:
                raise ValueError(f"the batch's scenarios must share {name}, got {sorted(map(str, vals))}")
        if s0.integrator != "rk4":
            raise ValueError("the batched simulator integrates with RK4 only")
        nominal = vehicle if vehicle is not None else s0.nominal_vehicle()
        if vehicle is None and len({s.vehicle for s in scenarios}) != 1:
            raise ValueError("the batch's scenarios must name the same vehicle (the controllers' model)")
        self.scenarios = scenarios
        self.n = n = len(scenarios)
        self.nominal = nominal
        self.physics_dt_s = 1.0 / s0.physics_rate_hz
        self.control_dt_s = 1.0 / s0.control_rate_hz
        self.steps_per_cycle = integer_ratio(s0.physics_rate_hz, s0.control_rate_hz, "physics_rate_hz",
                                             "control_rate_hz", s0.source)
        self.airborne = s0.start == "airborne"
        self.n_cycles = round(float(s0.duration_s) * s0.control_rate_hz)
        self.plant = BatchedQuadrotor([s.plant_params(nominal) for s in scenarios], self.physics_dt_s,
                                      pos_ned_m=[s.initial["pos_ned_m"] for s in scenarios],
                                      yaw_rad=[s.initial["yaw_rad"] for s in scenarios],
                                      ground=not self.airborne, trig=trig, backend=backend)
        self.wind = BatchedWind([s.wind for s in scenarios],
                                [s.rng("wind") if s.wind.get("gusts") else None for s in scenarios])
        self.sensors = BatchedSensors([s.noise for s in scenarios], [s.rng("sensors") for s in scenarios])
        self.observer_variant = observer
        if takeoff is not None and self.airborne:
            raise ValueError("a take-off phase needs a start on the ground, not start: airborne")
        self.takeoff = takeoff
        obs = None if observer == "none" else BatchedNNObserver(self._observers(gains, nominal, observer))
        self.controller = BatchedNdiFtsmc(nominal, gains, n, observer=obs)
        # one reference per distinct trajectory (sampled once per control instant)
        keys: dict[str, int] = {}
        self._traj_of = np.empty(n, dtype=int)
        self._trajs = []
        self._traj_keys: list[str] = []
        for i, s in enumerate(scenarios):
            key = repr(sorted(s.trajectory.items()))
            if key not in keys:
                keys[key] = len(self._trajs)
                self._trajs.append(s.make_trajectory())
                self._traj_keys.append(key)
            self._traj_of[i] = keys[key]

    def _observers(self, gains, nominal: VehicleParams, variant: str) -> list:
        """One NNObserver per vehicle as make_ndi_ftsmc builds it (one per distinct gain set:
        the batch copies their pre-trained weights)."""
        if variant not in ("mlnn", "slnn"):
            raise ValueError(f"observer must be none, mlnn or slnn, got {variant!r}")
        if gains is None or isinstance(gains, (Gains, str)):
            gains = [gains] * self.n
        if len(gains) != self.n:
            raise ValueError(f"{len(gains)} gain sets for {self.n} vehicles")
        built: dict = {}
        out = []
        for g in gains:
            key = g if isinstance(g, str) or g is None else id(g)
            if key not in built:
                gg = g if isinstance(g, Gains) else load_gains(g)
                cfg = dict(gg.observer or {})
                if variant == "slnn":
                    cfg["model"] = "slnn_f450"
                else:
                    cfg.setdefault("model", "mlnn_f450")
                built[key] = build_observer(cfg, nominal, gg.source)
            out.append(built[key])
        return out

    def _reference(self, t_s: float):
        """The references at ``t_s``: position, velocity, acceleration as (3, 1) when the batch
        flies one trajectory, else (3, N); yaw and yaw rate as floats or (N,)."""
        pts = [tr.sample(t_s) for tr in self._trajs]
        if len(pts) == 1:
            p = pts[0]
            return (np.array(p.pos_ned_m)[:, None], np.array(p.vel_ned_m_s)[:, None],
                    np.array(p.acc_ned_m_s2)[:, None], p.yaw_rad, p.yaw_rate_rad_s)
        idx = self._traj_of
        return (np.array([p.pos_ned_m for p in pts]).T[:, idx], np.array([p.vel_ned_m_s for p in pts]).T[:, idx],
                np.array([p.acc_ned_m_s2 for p in pts]).T[:, idx], np.array([p.yaw_rad for p in pts])[idx],
                np.array([p.yaw_rate_rad_s for p in pts])[idx])

    def _trajectory_table(self, j: int, n: int) -> tuple:
        """Trajectory j sampled at k·dt for k < n (the instants a take-off flight samples it
        at, counted from its own start): pos, vel, acc (n, 3), yaw, yaw rate (n,). Kept per
        process (a tuner flies the same trajectories trial after trial)."""
        key = (self._traj_keys[j], self.control_dt_s, n)
        tab = _TRAJECTORY_TABLES.get(key)
        if tab is None:
            tr = self._trajs[j]
            pts = [tr.sample(k * self.control_dt_s) for k in range(n)]
            tab = (np.array([p.pos_ned_m for p in pts]), np.array([p.vel_ned_m_s for p in pts]),
                   np.array([p.acc_ned_m_s2 for p in pts]), np.array([p.yaw_rad for p in pts]),
                   np.array([p.yaw_rate_rad_s for p in pts]))
            if len(_TRAJECTORY_TABLES) > 16:
                _TRAJECTORY_TABLES.clear()
            _TRAJECTORY_TABLES[key] = tab
        return tab

    def _takeoffs(self) -> tuple[list, np.ndarray]:
        """Each vehicle's take-off (run_closed_loop's: the trajectory anchored at the start
        point, lifted ``height_m``, no heading change) and its trajectory's offset (3, N)."""
        s = self.takeoff
        tos, offsets = [], np.zeros((3, self.n))
        for i in range(self.n):
            base = self._trajs[self._traj_of[i]]
            first = base.sample(0.0)
            p0 = self.plant.x[0:3, i].tolist()
            anchor = Anchor(p0[0], p0[1], p0[2], first.yaw_rad, first, keep_heading=False, lift_m=s.height_m)
            tos.append(Takeoff(AnchoredTrajectory(base, anchor).sample(0.0), p0[2], 0.0, s))
            offsets[:, i] = anchor.offset_ned_m
        return tos, offsets

    def run(self, n_cycles: int | None = None, record: bool = False,
            progress: Callable[[float], None] | None = None) -> BatchResult:
        """Fly ``n_cycles`` control periods of the trajectory (default the scenarios'
        duration; with a take-off phase each vehicle flies it first, for as long as its own
        take-off lasts). ``record``: keep the true state at every control instant (memory:
        cycles × 12 × N floats). ``progress``: called with the simulated time [s] every
        simulated second (it may raise to abandon the flight: a tuner's stop request)."""
        plant, wind, sensors, ctrl = self.plant, self.wind, self.sensors, self.controller
        n = self.n
        n_traj = self.n_cycles if n_cycles is None else int(n_cycles)
        dt = self.control_dt_s
        to_s = self.takeoff
        if to_s is not None:
            tos, offsets = self._takeoffs()
            tabs = [self._trajectory_table(j, max(1, n_traj)) for j in range(len(self._trajs))]
            tab_pos, tab_vel, tab_acc = (np.stack([t[c] for t in tabs]) for c in range(3))
            tab_yaw, tab_yaw_rate = (np.stack([t[c] for t in tabs]) for c in (3, 4))
            # the take-off's own length is not known in advance: its timeout bounds it (runner)
            n_max = n_traj + int(math.ceil((to_s.climb_time_s + to_s.timeout_s + 1.0) * self.scenarios[0].control_rate_hz))
            k_start = np.full(n, -1)
        else:
            n_max = n_traj
            k_start = np.zeros(n, dtype=int)
        meas = sensors.measure(plant.x)
        ctrl.reset(meas[0:3], plant.t_s, in_air=self.airborne, euler_rad=meas[6:9], gyro_rad_s=meas[9:12])
        sq = np.zeros((3, n))
        sq_att = np.zeros((3, n))
        counted = np.zeros(n)
        counted_att = np.zeros((3, n))
        effort = np.zeros(n)
        saturated = np.zeros(n)
        touched = np.zeros(n, dtype=bool)
        states = np.empty((n_max, 12, n)) if record else None
        alive = np.ones(n, dtype=bool)
        spc = self.steps_per_cycle
        obs = ctrl.observer
        trip_cycle = np.full(n, -1)
        a = plant._alloc
        flown = 0
        per_second = max(1, round(1.0 / dt))
        for k in range(n_max):
            t_k = k * dt
            if progress is not None and k % per_second == 0:
                progress(t_k)
            if to_s is None:
                rp, rv, ra, yaw, yaw_rate = self._reference(t_k)
                running = None
            else:
                for i in np.flatnonzero(k_start < 0):
                    mi = meas[:, i].tolist()
                    if tos[i].update(Measurement(plant.t_s, tuple(mi[6:9]), tuple(mi[9:12]), tuple(mi[0:3]),
                                                 tuple(mi[3:6]))):
                        k_start[i] = k
                started = k_start >= 0
                jk = k - k_start
                running = started & (jk < n_traj)
                # the runner stops a flight n_traj cycles after its trajectory started
                if not ((running | ~started) & plant.alive & ~ctrl.faulted).any():
                    break
                jj = np.clip(jk, 0, max(0, n_traj - 1))
                tj = self._traj_of
                rp = tab_pos[tj, jj].T + offsets
                rv = tab_vel[tj, jj].T.copy()
                ra = tab_acc[tj, jj].T.copy()
                yaw = tab_yaw[tj, jj]
                yaw_rate = tab_yaw_rate[tj, jj]
                for i in np.flatnonzero(~started):
                    r = tos[i].reference(t_k)
                    rp[:, i], rv[:, i], ra[:, i] = r.pos_ned_m, r.vel_ned_m_s, r.acc_ned_m_s2
                    yaw[i], yaw_rate[i] = r.yaw_rad, r.yaw_rate_rad_s
            x = plant.x
            if record:
                states[k] = x
            flown = k + 1
            # the true-state error of this row (runner: state at t_k against ref(t_k))
            alive = plant.alive & ~ctrl.faulted
            win = alive if running is None else alive & running
            err = rp - x[0:3]
            sq += np.where(win, err * err, 0.0)
            counted += win
            # the torque the rotors produce at t_k (Quadrotor.wrench: the allocation times Ω²)
            w2 = plant.omega * plant.omega
            tq = a[1:4, 0] * w2[0] + a[1:4, 1] * w2[1] + a[1:4, 2] * w2[2] + a[1:4, 3] * w2[3]
            effort += np.where(win, tq[0] * tq[0] + tq[1] * tq[1] + tq[2] * tq[2], 0.0)
            touched |= win & plant.on_ground
            u = ctrl.update(plant.t_s, meas[0:3], meas[3:6], meas[6:9], meas[9:12], rp, rv, ra, yaw, yaw_rate)
            sig = ctrl.signals
            cmd = np.stack((sig["phi_d"], sig["theta_d"], np.broadcast_to(yaw, (n,))))
            ea = wrap_angle(cmd - x[6:9])
            ok_att = win & np.isfinite(ea)
            sq_att += np.where(ok_att, ea * ea, 0.0)
            counted_att += ok_att
            saturated += win & (sig["tilt_limited"] | sig["thrust_limited"] | sig["torque_limited"])
            if obs is not None:
                trip_cycle[~obs.healthy & (trip_cycle < 0)] = k
            if ctrl.faulted.any():
                # the scalar runner would fly a fallback setpoint here; the batch stops the vehicle
                newly = ctrl.faulted & plant.alive
                plant.diverged_at_s[newly] = plant.t_s
                plant.alive &= ~ctrl.faulted
            plant.set_commands(u)
            for _ in range(spc):
                plant.step(wind.sample(plant.t_s, plant.x))
            meas = sensors.measure(plant.x)
        ok = plant.alive & ~ctrl.faulted
        with np.errstate(invalid="ignore", divide="ignore"):
            mse = (sq / counted).T
            mse_att = (sq_att / counted_att).T
            eff = effort / counted
            sat = saturated / counted
        trips = None if obs is None else [int(c) if c >= 0 else None for c in trip_cycle]
        if to_s is not None:
            t_start = np.where(k_start >= 0, k_start * dt, np.nan)
            timed_out = np.array([t.timed_out for t in tos])
        else:
            t_start, timed_out = np.zeros(n), np.zeros(n, dtype=bool)
        if record:
            states = states[:flown]
        times = np.arange(flown) * dt if record else None
        return BatchResult(mse, plant.x.copy(), plant.omega.copy(), ok, plant.diverged_at_s.copy(),
                           flown, plant.steps, states, times, trips, mse_att, eff, sat, touched,
                           counted.astype(int), t_start, timed_out)
