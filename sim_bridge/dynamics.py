"""The simulated F450: a nonlinear 6-DOF rigid body with rotors, motors, drag and a ground.

State (NED world, FRD body, SI): position, velocity (NED), ZYX Euler angles (φ, θ, ψ),
body rates (p, q, r), and the four rotor speeds Ω_i (PX4 Quad-X order).

    ṗ = v
    m v̇ = m g e_z − R(Θ)·[0, 0, T]ᵀ + F_drag(v − wind) + F_ext
    Θ̇ = R_W(φ, θ)·ω                                   (companion.frames.euler_rates)
    I ω̇ = −ω × (I ω) − ω × h − ḣ + τ − C ω + M_ext     (h = I_r Σ s_i Ω_i e_z)

(T, τ) come from the rotor speeds through the mixer's allocation (companion.mixer),
T_i = b Ω_i². −ω × h is the rotors' gyroscopic torque re-derived for FRD (the spec's
z-up τ_g = I_r[−qΩ_r, pΩ_r, 0] becomes (−q h, p h, 0) with h = I_r Σ s_i Ω_i, s_i the
FRD spin sign of companion.mixer.ROTOR_SPIN); −ḣ is the reaction torque of the motors
accelerating their rotors, the same angular-momentum balance (switchable).

Motors: each rotor speed follows its target Ω_c,i = params.rotor_speed_from_command(u_i)
(clipped to the speed limits) with a first-order lag of time constant τ_m. The command is
held over a physics step, so the lag has an exact solution Ω(s) = Ω_c + (Ω_0 − Ω_c)e^{−s/τ_m};
the RK4 stages evaluate it at s = 0, h/2, h. That keeps the rotor speeds exact, stays
4th order for the rigid body, and costs less than adding four stiff-ish states to RK4.

See docs/model.md for the ground contact, the integrators and the measured cost.
"""

from __future__ import annotations

import math
from typing import Sequence

from companion.frames import Vec3, euler_rates, rotation_matrix, wrap_pi
from companion.messages import VehicleState
from companion.mixer import ROTOR_SPIN, Mixer
from companion.vehicle import VehicleParams

INTEGRATORS = ("rk4", "euler")

#: Above this |θ| the Euler-rate kinematics (singular at 90°) can no longer be trusted.
THETA_LIMIT_RAD = math.radians(89.0)

# Ground contact: time constants of the friction that stops a vehicle resting on the
# ground (horizontal velocity, body rates) and of the legs levelling a tilted landing.
GROUND_FRICTION_TIME_S = 0.05
GROUND_LEVEL_TIME_S = 0.1


def _wrap(a: float) -> float:
    return a if -math.pi <= a < math.pi else wrap_pi(a)


class PlantDivergedError(RuntimeError):
    """The simulated state became non-finite or left the range the model is valid in."""


class Quadrotor:
    """The plant. ``step()`` advances ``dt_s``; everything in plain floats for speed."""

    def __init__(self, params: VehicleParams, dt_s: float = 0.001, integrator: str = "rk4",
                 pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0,
                 rotor_reaction_torque: bool = True, ground: bool = True):
        """``ground=False``: free flight with no ground at all (the paper's simulation): the
        vehicle starts in the air wherever ``pos_ned_m`` is, and down >= 0 is just a height."""
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator {integrator!r} unknown; one of {', '.join(INTEGRATORS)}")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= 0.05):
            raise ValueError(f"dt_s must be in (0, 0.05] s, got {dt_s!r}")
        self.params = params
        self.dt_s = float(dt_s)
        self.integrator = integrator
        self.rotor_reaction_torque = bool(rotor_reaction_torque)
        self.ground = bool(ground)
        self.mixer = Mixer(params)
        p = params
        self._m = p.mass_kg
        self._inv_m = 1.0 / p.mass_kg
        self._g = p.gravity_m_s2
        self._ix, self._iy, self._iz = p.inertia_kg_m2
        self._ir = p.rotor_inertia_kg_m2
        self._c1 = tuple(p.drag_linear_n_s_m)
        self._c2 = tuple(p.drag_quadratic_n_s2_m2)
        self._cr = tuple(p.rotational_damping_n_m_s)
        # Allocation from the mixer (one place for the geometry), times b: wrench = M · Ω².
        b = p.thrust_coeff_n_s2
        self._alloc = tuple(tuple(b * float(v) for v in row) for row in self.mixer.A)
        self._spin = tuple(float(s) for s in ROTOR_SPIN)
        tau = p.motor_time_constant_s
        self._tau_m = tau
        if tau > 0.0:
            self._e_half = math.exp(-0.5 * self.dt_s / tau)
            self._e_full = math.exp(-self.dt_s / tau)
        else:
            self._e_half = self._e_full = 0.0
        # RK4 with the derivative written out (_rk4_inline), bit-identical to _deriv's four
        # calls; only for this class's own _deriv (the rig's plant has another)
        self._fast_rk4 = integrator == "rk4" and type(self)._deriv is Quadrotor._deriv
        self._rt_cache = None
        self._fric = math.exp(-self.dt_s / GROUND_FRICTION_TIME_S)
        self._level = math.exp(-self.dt_s / GROUND_LEVEL_TIME_S)
        #: motor commands that were not finite (held at the previous value), counted
        self.bad_commands = 0
        self.reset(pos_ned_m, yaw_rad)

    # ------------------------------------------------------------------------------
    def reset(self, pos_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0, *,
              euler_rad: Sequence[float] | None = None, vel_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0),
              rates_frd_rad_s: Sequence[float] = (0.0, 0.0, 0.0),
              rotor_speeds_rad_s: Sequence[float] | None = None) -> None:
        """At rest at ``pos_ned_m`` with yaw ``yaw_rad``, level. On the ground if
        ``pos_ned_m[2] >= 0`` (rotors stopped); in the air otherwise, rotors at the hover
        speed (so a hover command keeps it there).

        The keyword-only arguments start from any other state instead (tests, scenarios
        that begin in flight): ``euler_rad`` overrides ``yaw_rad``; a start on the ground
        ignores the velocity, rates and tilt."""
        n, e, d = (float(v) for v in pos_ned_m)
        eul = (0.0, 0.0, float(yaw_rad)) if euler_rad is None else tuple(float(v) for v in euler_rad)
        vel = tuple(float(v) for v in vel_ned_m_s)
        rates = tuple(float(v) for v in rates_frd_rad_s)
        vals = (n, e, d) + eul + vel + rates
        if len(vals) != 12 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"initial state must be finite 3-vectors: pos {tuple(pos_ned_m)}, euler {eul}, "
                             f"vel {vel}, rates {rates}")
        if abs(eul[1]) > THETA_LIMIT_RAD:
            raise ValueError(f"initial pitch {eul[1]!r} rad is beyond the model's limit (|theta| < 89 deg)")
        self.t_s = 0.0
        self._steps = 0
        on_ground = self.ground and d >= 0.0
        if on_ground:
            # x = [n, e, d, vn, ve, vd, phi, theta, psi, p, q, r]
            self._x = [n, e, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, _wrap(eul[2]), 0.0, 0.0, 0.0]
        else:
            self._x = [n, e, d, *vel, eul[0], eul[1], _wrap(eul[2]), *rates]
        lo, hi = self.params.rotor_speed_min_rad_s, self.params.rotor_speed_max_rad_s
        if rotor_speeds_rad_s is None:
            w0 = 0.0 if on_ground else self.params.hover_rotor_speed_rad_s
            self._omega = [min(max(w0, lo), hi)] * 4
        else:
            ws = [float(w) for w in rotor_speeds_rad_s]
            if len(ws) != 4 or not all(math.isfinite(w) for w in ws):
                raise ValueError(f"rotor_speeds_rad_s must be 4 finite speeds, got {rotor_speeds_rad_s!r}")
            self._omega = [min(max(w, lo), hi) for w in ws]
        self._omega_cmd = list(self._omega)
        self._u = [0.0, 0.0, 0.0, 0.0]
        #: _omega_cmd[i] is rotor_speed_from_command(_u[i]) (False until the first step)
        self._w_cmd_valid = False
        self._on_ground = on_ground
        self._wind = (0.0, 0.0, 0.0)
        self._f_ext = (0.0, 0.0, 0.0)
        self._state: VehicleState | None = None
        self._sf: Vec3 | None = None

    # ------------------------------------------------------------------------------
    def _wrench(self, w):
        w1, w2, w3, w4 = w
        s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
        a = self._alloc
        return (a[0][0] * s1 + a[0][1] * s2 + a[0][2] * s3 + a[0][3] * s4,
                a[1][0] * s1 + a[1][1] * s2 + a[1][2] * s3 + a[1][3] * s4,
                a[2][0] * s1 + a[2][1] * s2 + a[2][2] * s3 + a[2][3] * s4,
                a[3][0] * s1 + a[3][1] * s2 + a[3][2] * s3 + a[3][3] * s4)

    def _deriv(self, x, thrust, tx, ty, tz, h, wind, fe, me):
        """State derivative, plain floats. (thrust, tx, ty, tz): rotor wrench; h: rotor
        angular momentum along body z; tz already contains −ḣ."""
        _, _, _, vn, ve, vd, phi, th, psi, p, q, r = x
        sf, cf = math.sin(phi), math.cos(phi)
        st, ct = math.sin(th), math.cos(th)
        sp, cp = math.sin(psi), math.cos(psi)
        # Third column of R (body z in NED): thrust acts along −z_body.
        r02 = cf * st * cp + sf * sp
        r12 = cf * st * sp - sf * cp
        r22 = cf * ct
        an, ae, ad = vn - wind[0], ve - wind[1], vd - wind[2]
        c1, c2 = self._c1, self._c2
        im = self._inv_m
        dvn = (-thrust * r02 - (c1[0] + c2[0] * abs(an)) * an + fe[0]) * im
        dve = (-thrust * r12 - (c1[1] + c2[1] * abs(ae)) * ae + fe[1]) * im
        dvd = self._g + (-thrust * r22 - (c1[2] + c2[2] * abs(ad)) * ad + fe[2]) * im
        qs = q * sf + r * cf
        ix, iy, iz = self._ix, self._iy, self._iz
        cr = self._cr
        dp = ((iy - iz) * q * r - q * h + tx - cr[0] * p + me[0]) / ix
        dq = ((iz - ix) * r * p + p * h + ty - cr[1] * q + me[1]) / iy
        dr = ((ix - iy) * p * q + tz - cr[2] * r + me[2]) / iz
        return (vn, ve, vd, dvn, dve, dvd, p + st / ct * qs, q * cf - r * sf, qs / ct, dp, dq, dr)

    def _rk4_inline(self, x, rt0, rth, rt1, wind, fe, me):
        """One classical RK4 step of _deriv, written out (no calls, no intermediate lists):
        the same floating-point operations in the same order as the generic path, so the
        same result to the bit (tested), at about half its cost."""
        sin, cos = math.sin, math.cos
        dt = self.dt_s
        hh = 0.5 * dt
        im, g = self._inv_m, self._g
        c1x, c1y, c1z = self._c1
        c2x, c2y, c2z = self._c2
        ix, iy, iz = self._ix, self._iy, self._iz
        crx, cry, crz = self._cr
        wn, we, wd = wind
        fen, fee, fed = fe
        mex, mey, mez = me
        n0, e0, d0, vn0, ve0, vd0, f0, t0, s0, p0, q0, r0 = x
        out = []
        # stage inputs: (state, rotor terms, step to the next stage's state)
        n, e, d, vn, ve, vd, phi, th, psi, p, q, r = x
        ks = []
        for stage in range(4):
            thrust, tx, ty, tz, h = (rt0, rth, rth, rt1)[stage]
            sf, cf = sin(phi), cos(phi)
            st, ct = sin(th), cos(th)
            sp, cp = sin(psi), cos(psi)
            r02 = cf * st * cp + sf * sp
            r12 = cf * st * sp - sf * cp
            r22 = cf * ct
            an, ae, ad = vn - wn, ve - we, vd - wd
            dvn = (-thrust * r02 - (c1x + c2x * abs(an)) * an + fen) * im
            dve = (-thrust * r12 - (c1y + c2y * abs(ae)) * ae + fee) * im
            dvd = g + (-thrust * r22 - (c1z + c2z * abs(ad)) * ad + fed) * im
            qs = q * sf + r * cf
            dp = ((iy - iz) * q * r - q * h + tx - crx * p + mex) / ix
            dq = ((iz - ix) * r * p + p * h + ty - cry * q + mey) / iy
            dr = ((ix - iy) * p * q + tz - crz * r + mez) / iz
            k = (vn, ve, vd, dvn, dve, dvd, p + st / ct * qs, q * cf - r * sf, qs / ct, dp, dq, dr)
            ks.append(k)
            if stage < 3:
                hs = hh if stage < 2 else dt
                (n, e, d, vn, ve, vd, phi, th, psi, p, q, r) = (
                    n0 + hs * k[0], e0 + hs * k[1], d0 + hs * k[2], vn0 + hs * k[3], ve0 + hs * k[4],
                    vd0 + hs * k[5], f0 + hs * k[6], t0 + hs * k[7], s0 + hs * k[8], p0 + hs * k[9],
                    q0 + hs * k[10], r0 + hs * k[11])
        k1, k2, k3, k4 = ks
        s6 = dt / 6.0
        for i in range(12):
            out.append(x[i] + s6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]))
        return out

    def _rotor_terms(self, w, w_cmd):
        """Wrench, angular momentum h and (if enabled) −ḣ folded into the yaw torque."""
        thrust, tx, ty, tz = self._wrench(w)
        s = self._spin
        h = self._ir * (s[0] * w[0] + s[1] * w[1] + s[2] * w[2] + s[3] * w[3])
        if self.rotor_reaction_torque and self._tau_m > 0.0:
            k = self._ir / self._tau_m
            tz -= k * (s[0] * (w_cmd[0] - w[0]) + s[1] * (w_cmd[1] - w[1])
                       + s[2] * (w_cmd[2] - w[2]) + s[3] * (w_cmd[3] - w[3]))
        return thrust, tx, ty, tz, h

    # ------------------------------------------------------------------------------
    def step(self, motor_commands: Sequence[float], wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0),
             ext_force_ned_n: Vec3 = (0.0, 0.0, 0.0), ext_torque_frd_nm: Vec3 = (0.0, 0.0, 0.0)) -> VehicleState:
        """Advance ``dt_s`` with motor commands u_i ∈ [0, 1] (PX4 order) held over the step."""
        self.advance_step(motor_commands, wind_ned_m_s, ext_force_ned_n, ext_torque_frd_nm)
        return self.state

    def advance_step(self, motor_commands: Sequence[float], wind_ned_m_s: Vec3 = (0.0, 0.0, 0.0),
                     ext_force_ned_n: Vec3 = (0.0, 0.0, 0.0), ext_torque_frd_nm: Vec3 = (0.0, 0.0, 0.0)) -> None:
        """:meth:`step` without building the state object (the simulation's inner loop)."""
        par = self.params
        u = self._u
        w_cmd = self._omega_cmd
        for i in range(4):
            ui = motor_commands[i]
            if ui == u[i] and self._w_cmd_valid:
                continue          # the same command as the step before (inner loops run slower): same target
            if ui == ui and ui not in (math.inf, -math.inf):
                u[i] = ui
                w_cmd[i] = par.rotor_speed_from_command(ui)
            else:
                self.bad_commands += 1
        self._w_cmd_valid = True
        w0 = self._omega
        if self._tau_m > 0.0:
            eh, ef = self._e_half, self._e_full
            w_half = [c + (a - c) * eh for a, c in zip(w0, w_cmd)]
            w_end = [c + (a - c) * ef for a, c in zip(w0, w_cmd)]
        else:
            w0 = w_half = w_end = list(w_cmd)
        wind = (float(wind_ned_m_s[0]), float(wind_ned_m_s[1]), float(wind_ned_m_s[2]))
        fe = (float(ext_force_ned_n[0]), float(ext_force_ned_n[1]), float(ext_force_ned_n[2]))
        me = (float(ext_torque_frd_nm[0]), float(ext_torque_frd_nm[1]), float(ext_torque_frd_nm[2]))
        self._wind, self._f_ext = wind, fe
        x = self._x
        dt = self.dt_s
        cache = self._rt_cache
        if cache is not None and cache[0] is w0 and cache[1] == w_cmd:
            rt0 = cache[2]      # the last step's end: the same rotor speeds and targets
        else:
            rt0 = self._rotor_terms(w0, w_cmd)
        self._rt_cache = None

        if self._on_ground and not self._lifts_off(x, rt0[0], wind, fe):
            self._ground_hold(x)
        else:
            self._on_ground = False
            d = self._deriv
            if self._fast_rk4:
                rt_end = self._rotor_terms(w_end, w_cmd)
                x = self._rk4_inline(x, rt0, self._rotor_terms(w_half, w_cmd), rt_end, wind, fe, me)
                self._rt_cache = (w_end, list(w_cmd), rt_end)
            elif self.integrator == "rk4":
                k1 = d(x, *rt0, wind, fe, me)
                hh = 0.5 * dt
                rth = self._rotor_terms(w_half, w_cmd)
                x2 = [a + hh * b for a, b in zip(x, k1)]
                k2 = d(x2, *rth, wind, fe, me)
                x3 = [a + hh * b for a, b in zip(x, k2)]
                k3 = d(x3, *rth, wind, fe, me)
                x4 = [a + dt * b for a, b in zip(x, k3)]
                k4 = d(x4, *self._rotor_terms(w_end, w_cmd), wind, fe, me)
                s6 = dt / 6.0
                x = [a + s6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
            else:
                k1 = d(x, *rt0, wind, fe, me)
                x = [a + dt * b for a, b in zip(x, k1)]
            if x[2] >= 0.0 and self.ground:
                # Touchdown: inelastic, the legs take the vertical speed; no bounce.
                x[2] = 0.0
                if x[5] > 0.0:
                    x[5] = 0.0
                self._on_ground = True
            self._x = x
        if not -math.pi <= x[8] < math.pi:   # wrap only when needed: wrap_pi rounds
            x[8] = wrap_pi(x[8])
        self._omega = w_end
        self._steps += 1
        self.t_s = self._steps * dt  # no drift from summing dt
        self._state = None
        self._sf = None
        self._check(x)

    def _lifts_off(self, x, thrust, wind, fe) -> bool:
        """On the ground: does the net vertical force (thrust, drag, external) point up?"""
        phi, th = x[6], x[7]
        ad = x[5] - wind[2]
        c1, c2 = self._c1, self._c2
        fd = -thrust * math.cos(phi) * math.cos(th) - (c1[2] + c2[2] * abs(ad)) * ad + fe[2]
        return self._g * self._m + fd < 0.0

    def _ground_hold(self, x) -> None:
        """Resting on the ground: z = 0, no vertical motion; friction stops horizontal
        motion and rotation, the legs level the vehicle; yaw stays where it is."""
        f = self._fric
        x[2] = 0.0
        x[5] = 0.0
        x[0] += x[3] * self.dt_s
        x[1] += x[4] * self.dt_s
        x[3] *= f
        x[4] *= f
        x[6] *= self._level
        x[7] *= self._level
        x[9] *= f
        x[10] *= f
        x[11] *= f

    def _check(self, x) -> None:
        # one sum is finite iff every term is, unless it overflows: then the full check below
        if (math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5] + x[6] + x[7] + x[8] + x[9] + x[10] + x[11])
                and abs(x[7]) <= THETA_LIMIT_RAD):
            return
        for v in x:
            if not math.isfinite(v):
                raise PlantDivergedError(f"plant state became non-finite at t = {self.t_s:.4f} s: {x}")
        if abs(x[7]) > THETA_LIMIT_RAD:
            raise PlantDivergedError(
                f"pitch {math.degrees(x[7]):.1f} deg at t = {self.t_s:.4f} s: the vehicle is flipping; "
                "the Euler-angle model is singular at 90 deg")

    # ------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        """The true state now (built once per step, on demand)."""
        if self._state is None:
            x = self._x
            self._state = VehicleState(
                t_s=self.t_s,
                pos_ned_m=(x[0], x[1], x[2]),
                vel_ned_m_s=(x[3], x[4], x[5]),
                euler_rad=(x[6], x[7], x[8]),
                rates_frd_rad_s=(x[9], x[10], x[11]),
                rotor_speeds_rad_s=tuple(self._omega),  # type: ignore[arg-type]
                on_ground=self._on_ground,
            )
        return self._state

    @property
    def on_ground(self) -> bool:
        return self._on_ground

    @property
    def motor_commands(self) -> tuple[float, float, float, float]:
        """The motor commands currently held (after rejecting non-finite ones)."""
        return tuple(self._u)  # type: ignore[return-value]

    @property
    def wrench(self) -> tuple[float, float, float, float]:
        """Rotor thrust T [N] and torques (τx, τy, τz) [N m] at the current rotor speeds."""
        return self._wrench(self._omega)

    @property
    def specific_force_frd_m_s2(self) -> Vec3:
        """What an ideal accelerometer reads now: (a − g)/body, i.e. non-gravitational force / m
        in FRD; on the ground the ground's reaction (−g along the body's up)."""
        if self._sf is None:
            x = self._x
            rm = rotation_matrix(x[6], x[7], x[8])
            if self._on_ground:
                fn, fe_, fd = 0.0, 0.0, -self._g * self._m
                tb = 0.0
            else:
                thrust = self._wrench(self._omega)[0]
                wind, fe = self._wind, self._f_ext
                c1, c2 = self._c1, self._c2
                a = (x[3] - wind[0], x[4] - wind[1], x[5] - wind[2])
                fn = -(c1[0] + c2[0] * abs(a[0])) * a[0] + fe[0]
                fe_ = -(c1[1] + c2[1] * abs(a[1])) * a[1] + fe[1]
                fd = -(c1[2] + c2[2] * abs(a[2])) * a[2] + fe[2]
                tb = thrust
            im = self._inv_m
            # Rᵀ·F_world / m, then the thrust along −z_body.
            self._sf = ((rm[0][0] * fn + rm[1][0] * fe_ + rm[2][0] * fd) * im,
                        (rm[0][1] * fn + rm[1][1] * fe_ + rm[2][1] * fd) * im,
                        (rm[0][2] * fn + rm[1][2] * fe_ + rm[2][2] * fd) * im - tb * im)
        return self._sf

    def euler_rates(self) -> Vec3:
        """(φ̇, θ̇, ψ̇) now."""
        x = self._x
        return euler_rates(x[6], x[7], x[9], x[10], x[11])

    def angular_momentum_frd(self) -> Vec3:
        """Body + rotor angular momentum about the centre of mass, in FRD."""
        x = self._x
        s = self._spin
        w = self._omega
        h = self._ir * (s[0] * w[0] + s[1] * w[1] + s[2] * w[2] + s[3] * w[3])
        return (self._ix * x[9], self._iy * x[10], self._iz * x[11] + h)
