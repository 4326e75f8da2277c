"""The emulated PX4 inner loops: a setpoint as the companion sends it → four motor commands.

Used by the in-process runner (sim_bridge.runner) and by the MAVLink bridge, so both fly the
setpoints through exactly the same code: one compiled kernel per cycle,
companion.control.px4_loops.inner_loops (the attitude P law, the body-rate PID, PX4's gyro
filters, the allocator and companion.mixer, each written once there); PX4's gains from
companion.control.cascaded_pid.Px4Gains. :class:`BatchedPx4InnerLoops` runs the same kernel
for N vehicles (px4_loops.inner_loops_n), row i being what :class:`Px4InnerLoops` gives
vehicle i.

Setpoint semantics (as PX4 in OFFBOARD, see docs/bridge.md and the MAVLink spec):

* :class:`~companion.messages.AttitudeTarget` (SET_ATTITUDE_TARGET, attitude): quaternion
  body→NED tracked by the attitude loop, ``yaw_rate_ff_rad_s`` added about the world z axis,
  the rate loop then makes torques; ``thrust_norm`` is PX4's normalised collective thrust
  0..1 (companion.vehicle: thrust_norm = T / thrust_max_n).
* :class:`~companion.messages.RatesTarget` (SET_ATTITUDE_TARGET, body rates): straight to
  the rate loop.
* :class:`~companion.messages.ActuatorTarget` (SET_ACTUATOR_CONTROL_TARGET group 0): torques
  and thrust already normalised, mixed directly (the rate loop's state is left alone).

Invalid setpoints (non-finite numbers, a quaternion without direction) are rejected and
counted (``rejected``); the last good one stays in force, or, if there never was one, a
level attitude at hover thrust. A flying process must not die on bad input.

What runs, as PX4 v1.15 (measured against PX4 SIH: benchmarks/px4_loops.py, docs/bridge.md
"inner loops vs PX4"):

* the gyro through PX4's sensor pipeline: a 2nd-order Butterworth low pass at
  IMU_GYRO_CUTOFF (40 Hz) for the rate loop, the D term's angular acceleration the raw
  gyro's derivative low-passed at IMU_DGYRO_CUTOFF (30 Hz, 2nd order);
* the attitude P law (AttitudeControl.cpp) and the rate PID (RateControl.cpp),
  PX4's default MC_* gains;
* :class:`Px4Allocator`, PX4's control allocator: the pseudo-inverse of the rotors'
  effectiveness with PX4's normalisation (for the X quad a roll or pitch torque of 1 moves
  each motor by 1/√2 and a yaw torque of 1 by 1, where companion.mixer's normalisation
  moves them by 1/2), the sequential desaturation of MC_AIRMODE, clipping, the unallocated
  torque fed back to the rate integrators; then the output's thrust model THR_MDL_FAC (the
  simulated ESC is thrust-linear, as SIH's: THR_MDL_FAC = 0, PX4's default, describes it).

The PX4 parameters come from :class:`~companion.control.cascaded_pid.Px4Gains` (PX4 names, see
``Px4Gains.from_params``), so one PX4 parameter file configures PX4 and the emulation
(:meth:`Px4InnerLoops.apply_params`).

For PX4's own modes (hold, takeoff, land) the bridge runs
:class:`companion.control.cascaded_pid.PositionController` (``.position`` here, PX4
defaults) and feeds its AttitudeTarget to :meth:`Px4InnerLoops.motor_commands`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion import jit
from companion.control import px4_loops as L
from companion.control.cascaded_pid import (
    AttitudeController,
    PositionController,
    Px4Gains,
    RateController,
)
from companion.control.px4_loops import MODE_ACTUATORS, MODE_ATTITUDE, MODE_RATES
from companion.control.px4_loops import LowPass2p, Px4Allocator  # noqa: F401  (tests import them from here)
from companion.frames import euler_to_quat
from companion.messages import ActuatorTarget, AttitudeTarget, Measurement, RatesTarget, Setpoint, elapsed_s
from companion.mixer import Mixer
from companion.vehicle import VehicleParams

Vec3 = tuple[float, float, float]


@jit.njit_cached("boolean(int64, float64, float64, float64, float64, float64, float64)", inline="always")
def setpoint_numbers_valid(kind, v0, v1, v2, v3, thrust_norm, yaw_rate_ff):
    """The rule for a setpoint's numbers (px4_loops.MODE_*): every one finite, an attitude
    quaternion (v0..v3) with a direction; rates and torques are v0..v2."""
    if kind == MODE_ATTITUDE:
        n = v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
        return math.isfinite(n + thrust_norm + yaw_rate_ff) and n > 1e-6
    return math.isfinite(v0 + v1 + v2 + thrust_norm)


def setpoint_is_valid(sp: Setpoint) -> bool:
    """True if every number in ``sp`` is finite (and a quaternion has a direction)."""
    try:
        if isinstance(sp, AttitudeTarget):
            q = sp.q
            return setpoint_numbers_valid(MODE_ATTITUDE, q[0], q[1], q[2], q[3], sp.thrust_norm, sp.yaw_rate_ff_rad_s)
        if isinstance(sp, RatesTarget):
            r = sp.rates_frd_rad_s
            return setpoint_numbers_valid(MODE_RATES, r[0], r[1], r[2], 0.0, sp.thrust_norm, 0.0)
        if isinstance(sp, ActuatorTarget):
            t = sp.torque_norm
            return setpoint_numbers_valid(MODE_ACTUATORS, t[0], t[1], t[2], 0.0, sp.thrust_norm, 0.0)
    except (TypeError, IndexError, ValueError):
        return False
    return False


def loop_dt_s(t_s: float, t_last_s: float | None, dt_nominal_s: float) -> float:
    """The rate loop's dt from the sample times, as PX4 (and CascadedPid) take it; the nominal
    period for the first sample or an interval outside 0.2–5 periods."""
    dt = dt_nominal_s if t_last_s is None else elapsed_s(t_s, t_last_s)
    return dt if 0.2 * dt_nominal_s <= dt <= 5.0 * dt_nominal_s else dt_nominal_s


class Px4InnerLoops:
    """PX4's gyro filters + attitude P + rate PID + control allocation, driven at ``rate_hz``.

    State and parameters are one row each (:attr:`state`, :attr:`par`, px4_loops.IS_* and
    IP_*); ``rate`` is a RateController over the rate PID's part of that row, ``attitude`` and
    ``allocator`` hold the parameters copied into it.
    """

    def __init__(self, params: VehicleParams, rate_hz: float = 250.0, gains: Px4Gains | None = None,
                 backend: str | None = None):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"inner-loop rate must be positive, got {rate_hz}")
        self.params = params
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self._backend = jit.resolve_backend(backend)
        self.mixer = Mixer(params, self._backend)
        self.position = PositionController(params, gains or Px4Gains(), self.rate_hz)
        self.hover_thrust = self.position.hover_thrust
        #: the kernel's state (px4_loops.IS_*) and parameters (px4_loops.IP_*)
        self.state = np.zeros(L.N_INNER_ST)
        self.par = np.zeros(L.N_INNER_PAR)
        self._cycle = jit.select(L.inner_loops, self._backend)
        self._configure(gains or Px4Gains())
        self.reset()

    def _configure(self, gains: Px4Gains) -> None:
        old = getattr(self, "gains", None)
        self.gains = gains
        st, par = self.state, self.par
        self.attitude = AttitudeController(gains, self._backend)
        rate_state = st[L.IS_RATE:L.IS_RATE + L.N_RATE_ST]
        carried = rate_state.copy()
        self.rate = RateController(gains, self.rate_hz, self._backend, state=rate_state)
        if old is not None:
            # as PX4 on a parameter change: the integrators carry on (within the new limits),
            # and so do the D term's input and the saturation flags
            rate_state[:] = carried
            rate_state[L.RATE_LAST_OK] = 0.0
            ri = self.rate.rate_int
            for k, lim in enumerate(self.rate.int_lim):
                ri[k] = min(max(float(ri[k]), -lim), lim)
        self.allocator = Px4Allocator(self.mixer, int(round(gains.mc_airmode)), gains.thr_mdl_fac, self._backend)
        par[L.IP_ATT:L.IP_ATT + L.N_ATT_PAR] = self.attitude.par
        par[L.IP_RATE:L.IP_RATE + L.N_RATE_PAR] = self.rate.par
        par[L.IP_ALLOC:L.IP_ALLOC + 4 * L.N_ALLOC_ROWS] = self.allocator.table.ravel()
        par[L.IP_AIRMODE] = self.allocator.airmode
        par[L.IP_THR_MDL_FAC] = self.allocator.thr_mdl_fac
        par[L.IP_DT] = self.dt_s
        for p_at, s_at, name in ((L.IP_GYRO_LP, L.IS_GYRO_LP, "imu_gyro_cutoff"),
                                 (L.IP_DGYRO_LP, L.IS_DGYRO_LP, "imu_dgyro_cutoff")):
            cutoff = getattr(gains, name)
            if old is None or getattr(old, name) != cutoff:   # a new filter starts again at rest
                par[p_at:p_at + L.N_LP_PAR] = L.lowpass2p_coefficients(self.rate_hz, cutoff)
                st[s_at:s_at + 3 * L.N_LP_ST] = 0.0

    def apply_params(self, values, source: str | None = None) -> None:
        """Take PX4 parameter values for the attitude, rate, filter and allocation stages: a
        mapping of PX4 names (any case; e.g. ``dict`` of the bridge's ParamStore), unknown
        names ignored, known ones range-checked (ConfigError naming the parameter; nothing
        changes then). In flight, as PX4: integrators and the setpoint in force carry on."""
        merged = {f: getattr(self.gains, f) for f in self.gains.__dataclass_fields__}
        merged.update({str(k).lower(): v for k, v in dict(values).items()})
        self._configure(Px4Gains.from_params(merged, source))

    def reset(self) -> None:
        self.state[:] = 0.0        # the rate PID, the filters (start again at rest), the outputs
        self.position.reset()
        self._t_last: float | None = None
        self._last_good: Setpoint | None = None
        self.rejected = 0

    # last loop outputs, for logging and for the bridge's ATTITUDE_TARGET stream
    @property
    def rates_sp(self) -> Vec3:
        return tuple(self.state[L.IS_RATES_SP:L.IS_RATES_SP + 3].tolist())  # type: ignore[return-value]

    @property
    def torque_norm(self) -> Vec3:
        """PX4's normalisation (Px4Allocator), or an ActuatorTarget's as given."""
        return tuple(self.state[L.IS_TORQUE:L.IS_TORQUE + 3].tolist())  # type: ignore[return-value]

    @property
    def thrust_norm(self) -> float:
        return float(self.state[L.IS_THRUST])

    @property
    def rates_filtered(self) -> Vec3:
        return tuple(self.state[L.IS_RATES_F:L.IS_RATES_F + 3].tolist())  # type: ignore[return-value]

    def _accept(self, sp: Setpoint | None, meas: Measurement) -> Setpoint:
        if sp is not None and setpoint_is_valid(sp):
            self._last_good = sp
            return sp
        if sp is not None:
            self.rejected += 1
        if self._last_good is not None:
            return self._last_good
        yaw = meas.euler_rad[2] if math.isfinite(meas.euler_rad[2]) else 0.0
        return AttitudeTarget(q=euler_to_quat(0.0, 0.0, yaw), thrust_norm=self.hover_thrust)

    def motor_commands(self, setpoint: Setpoint | None, state_like: Measurement,
                       landed: bool = False) -> tuple[float, float, float, float]:
        """One inner-loop cycle (dt = 1/rate_hz): setpoint + measurement → motor commands u_i ∈ [0, 1]."""
        sp = self._accept(setpoint, state_like)
        t = state_like.t_s
        dt = loop_dt_s(t, self._t_last, self.dt_s)
        self._t_last = t
        g = state_like.gyro_frd_rad_s
        landed = True if landed else False   # noqa: SIM210 - any truthy value, as before (the kernel takes a bool)
        if isinstance(sp, AttitudeTarget):
            q = state_like.quat
            if q is None:
                q = euler_to_quat(*state_like.euler_rad)
            s = sp.q
            return self._cycle(self.state, self.par, L.MODE_ATTITUDE, dt, g[0], g[1], g[2], q[0], q[1], q[2], q[3],
                               s[0], s[1], s[2], s[3], sp.yaw_rate_ff_rad_s, sp.thrust_norm, landed)
        if isinstance(sp, RatesTarget):
            mode, s = L.MODE_RATES, sp.rates_frd_rad_s
        else:
            mode, s = L.MODE_ACTUATORS, sp.torque_norm
        return self._cycle(self.state, self.par, mode, dt, g[0], g[1], g[2], 1.0, 0.0, 0.0, 0.0,
                           s[0], s[1], s[2], 0.0, 0.0, sp.thrust_norm, landed)


class BatchedPx4InnerLoops:
    """N vehicles' emulated PX4 (px4_loops.inner_loops_n), one row of state and parameters
    each, on one clock: row i gives what a :class:`Px4InnerLoops` of vehicle i's airframe and
    gains gives it, to the bit. ``params`` and ``gains``: one for every vehicle, or a sequence
    of N. Setpoints are taken as given (the caller checks them: no last-good fallback here)."""

    MODES = {"actuators": L.MODE_ACTUATORS, "rates": L.MODE_RATES, "attitude": L.MODE_ATTITUDE}

    def __init__(self, params: VehicleParams | Sequence[VehicleParams], n: int | None = None,
                 rate_hz: float = 250.0, gains: Px4Gains | Sequence[Px4Gains] | None = None,
                 backend: str | None = None):
        plist = [params] if isinstance(params, VehicleParams) else list(params)
        glist = [gains] if gains is None or isinstance(gains, Px4Gains) else list(gains)
        n = n if n is not None else max(len(plist), len(glist))
        for name, lst in (("params", plist), ("gains", glist)):
            if len(lst) not in (1, n):
                raise ValueError(f"BatchedPx4InnerLoops: {len(lst)} {name} for {n} vehicles (give 1 or {n})")
        self.n = n
        rows: dict = {}
        self.par = np.empty((n, L.N_INNER_PAR))
        #: (N,) each vehicle's hover thrust (Px4InnerLoops.hover_thrust: a fallback's level setpoint)
        self.hover_thrust = np.empty(n)
        for i in range(n):
            p, g = plist[i % len(plist)], glist[i % len(glist)]
            key = (id(p), id(g))
            if key not in rows:
                one = Px4InnerLoops(p, rate_hz, g, backend)
                rows[key] = (one.par, one.hover_thrust)
                self.rate_hz, self.dt_s = one.rate_hz, one.dt_s
            self.par[i], self.hover_thrust[i] = rows[key]
        self.state = np.zeros((n, L.N_INNER_ST))
        self._cycle = jit.select(L.inner_loops_n, backend)
        self._u = np.zeros((n, 4))
        self._t_last: float | None = None

    def reset(self) -> None:
        self.state[:] = 0.0
        self._t_last = None

    @property
    def rates_sp(self) -> np.ndarray:
        """(N, 3) the last rate setpoints [rad/s] (a view)."""
        return self.state[:, L.IS_RATES_SP:L.IS_RATES_SP + 3]

    @property
    def torque_norm(self) -> np.ndarray:
        """(N, 3) the last torques (a view)."""
        return self.state[:, L.IS_TORQUE:L.IS_TORQUE + 3]

    def motor_commands(self, t_s: float, mode, gyro_frd_rad_s, setpoint, thrust_norm, *, quat=None,
                       yaw_rate_ff_rad_s=None, landed=None) -> np.ndarray:
        """One cycle at time ``t_s`` of every vehicle: ``mode`` (N,) or one of MODES' values
        (or names), ``gyro_frd_rad_s`` (N, 3), ``setpoint`` (N, 4) — the attitude quaternion
        (MODE_ATTITUDE), the rates (MODE_RATES) or torques (MODE_ACTUATORS) in the first three —,
        ``thrust_norm`` (N,), ``quat`` (N, 4) the attitudes (needed in MODE_ATTITUDE),
        ``yaw_rate_ff_rad_s`` (N,), ``landed`` (N,) → motor commands (N, 4) (the array is
        reused by the next call)."""
        n = self.n
        dt = loop_dt_s(t_s, self._t_last, self.dt_s)
        self._t_last = t_s
        if isinstance(mode, str):
            mode = self.MODES[mode]
        if np.shape(setpoint) == (n, 3):
            setpoint = np.concatenate([np.asarray(setpoint, dtype=np.float64), np.zeros((n, 1))], axis=1)
        self._cycle(self.state, self.par, _rows(mode, (n,), "mode", np.int64), float(dt),
                    _rows(gyro_frd_rad_s, (n, 3), "gyro_frd_rad_s"),
                    _rows((1.0, 0.0, 0.0, 0.0) if quat is None else quat, (n, 4), "quat"),
                    _rows(setpoint, (n, 4), "setpoint"),
                    _rows(0.0 if yaw_rate_ff_rad_s is None else yaw_rate_ff_rad_s, (n,), "yaw_rate_ff_rad_s"),
                    _rows(thrust_norm, (n,), "thrust_norm"),
                    _rows(False if landed is None else landed, (n,), "landed", np.bool_), self._u)
        return self._u


def _rows(v, shape: tuple[int, ...], name: str, dtype=np.float64) -> np.ndarray:
    """``v`` as a writable C-contiguous array of ``shape`` (a copy unless it is one already)."""
    if isinstance(v, np.ndarray) and v.shape == shape and v.dtype == dtype and v.flags.c_contiguous \
            and v.flags.writeable:
        return v
    out = np.empty(shape, dtype=dtype)
    try:
        out[...] = v
    except ValueError:
        raise ValueError(f"BatchedPx4InnerLoops.motor_commands: {name} must be {shape}, "
                         f"got {np.shape(v)}") from None
    return out
