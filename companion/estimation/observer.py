"""The NN Luenberger observer of the paper's eq. 16 (MLNN, and the single-layer baseline
through the same code), its online weight adaptation with e-modification (eq. 21–23), and
a health monitor with a fallback estimator.

State x̂ = [Θ̂; ω̂] = [φ̂, θ̂, ψ̂, p̂, q̂, r̂], output ŷ = Θ̂ (the measured Euler angles):

    Θ̂̇ = R_W(φ̂, θ̂)·ω̂ + γ·e_y          e_y = wrap(y − ŷ)
    ω̂̇ = Ĝ(x_nn) + β·e_y               Ĝ: the network's angular-acceleration estimate

**[reading]** The paper (and spec §5) writes A_p = [[0, I], [0, 0]], i.e. Θ̇ ≈ ω. We keep the
real kinematics Θ̇ = R_W·ω so that p̂, q̂, r̂ are body rates (what the gyro and the
controllers speak); near level flight R_W ≈ I and the two agree.

Discretisation: per axis the linear part is ż = H z + u with H = [[−γ, 1], [−β, 0]],
u = [γ y + (R_W ω̂ − ω̂)_i, β y + Ĝ_i]; it is advanced exactly from one sample to the
next (y linear between the samples, Ĝ and the coupling held): see :func:`discretise`.
That is stable for any γ, β > 0 and dt, where explicit Euler would need |1 + λ dt| < 1
for both poles. The estimate returned by update() is the state at the new sample's time.

Adaptation: H_full = A − L C, B = [0; I]. For L = [γ I; β I], C H_full⁻¹ B = −I/β exactly
(docs/observer.md), so the output-layer signal is δ_L = −(C H⁻¹ B)ᵀ e_y = e_y / β,
back-propagated through the sigmoid layers; Ŵ̇ = ϑ δ hᵀ − Υ‖e_y‖ Ŵ (biases with μ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..frames import body_rates_from_euler_rates, euler_rates, wrap_pi
from .config import observer_config, per_layer
from .network import Mlp

Vec3 = tuple[float, float, float]

#: Inputs of the network, in order, as the run time forms them (the trainer uses the same).
#: Ĝ is the mean angular acceleration over the coming step [t_k, t_k+1], from the state at
#: t_k: measured roll/pitch at t_k, estimated rates at t_k, the torque acting at mid-step
#: (the command through the actuator lag) and the part of the command the rotors have not
#: followed yet (command − acting torque: the rotors' acceleration reaction, chiefly in
#: yaw), and the same two for the collective thrust (the rotor speeds, on which the
#: reaction and the gyroscopic torque depend).
INPUT_NAMES = ("phi_rad", "theta_rad", "p_hat_rad_s", "q_hat_rad_s", "r_hat_rad_s",
               "tau_x_nm", "tau_y_nm", "tau_z_nm", "dtau_x_nm", "dtau_y_nm", "dtau_z_nm",
               "thrust_n", "dthrust_n")
OUTPUT_NAMES = ("g_p_rad_s2", "g_q_rad_s2", "g_r_rad_s2")


@dataclass(frozen=True)
class RateEstimate:
    """What :meth:`NNObserver.update` returns (field names as in messages.StateEstimate)."""

    euler_rad: Vec3
    rates_frd_rad_s: Vec3
    healthy: bool
    reason: str = ""


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix (scaling and squaring, Taylor; no scipy)."""
    a = np.asarray(a, dtype=np.float64)
    norm = float(np.abs(a).sum(axis=1).max())
    s = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    x = a / (2.0 ** s)
    term = np.eye(a.shape[0])
    out = term.copy()
    for k in range(1, 20):
        term = term @ x / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def discretise(gamma: float, beta: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis exact discretisation of ż = H z + u, H = [[−γ, 1], [−β, 0]], over dt with
    u = u₀ + Δu·s/dt (first-order hold): z⁺ = Φ z + Ψ u₀ + Q Δu, where
    Φ = e^{H dt}, Ψ = ∫₀^dt e^{Hτ} dτ = H⁻¹(Φ − I),
    Q = (1/dt) ∫₀^dt e^{H(dt−s)} s ds = Ψ − H⁻¹Φ + H⁻¹Ψ/dt."""
    h = np.array([[-gamma, 1.0], [-beta, 0.0]])
    phi = expm(h * dt_s)
    psi = np.linalg.solve(h, phi - np.eye(2))
    q = psi - np.linalg.solve(h, phi) + np.linalg.solve(h, psi) / dt_s
    return phi, psi, q


def error_matrices(gamma: float, beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A − L C, B, C) of the linear observer for L = [γ I; β I] (6×6, 6×3, 3×6)."""
    i3, z3 = np.eye(3), np.zeros((3, 3))
    a = np.block([[z3, i3], [z3, z3]])
    c = np.hstack([i3, z3])
    b = np.vstack([z3, i3])
    l_m = np.vstack([gamma * i3, beta * i3])
    return a - l_m @ c, b, c


def output_sensitivity(gamma: float, beta: float) -> float:
    """The scalar s with C (A − L C)⁻¹ B = s·I: analytically −1/β (any γ)."""
    return -1.0 / beta


class NNObserver:
    """MLNN / single-layer NN Luenberger rate observer (the brief's ``RateObserver``).

    The reference implementation and the specification of the fused kernel
    (companion.estimation.fused.FusedNNObserver, what the factories build by default)."""

    backend = "reference"

    def __init__(self, net: Mlp, config: dict[str, Any] | None = None, *, variant: str = "mlnn",
                 torque_lag_s: float = 0.0, hover_thrust_n: float = 0.0, source: str = "<observer>",
                 model_info: dict | None = None):
        cfg = observer_config(config, source)
        if net.n_in != len(INPUT_NAMES) or net.n_out != 3:
            raise ValueError(f"network has {net.n_in} inputs / {net.n_out} outputs; the observer needs "
                             f"{len(INPUT_NAMES)} / 3")
        self.config = cfg
        self.variant = variant
        self.source = source
        self.model_info = dict(model_info or {})
        self.gamma = float(cfg["gamma"])
        self.beta = float(cfg["beta"])
        self.upsilon = float(cfg["upsilon"])
        self.adapt_enabled = bool(cfg["adapt"])
        self.adapt_normalise = cfg["adaptation_normalisation"] == "layer_input"
        self.g_max = float(cfg["g_max_rad_s2"])
        self.torque_lag_s = float(torque_lag_s)
        self.hover_thrust_n = float(hover_thrust_n)
        h = cfg["health"]
        self.weight_norm_max = float(h["weight_norm_max"])
        self.gyro_dev_max = float(h["gyro_deviation_rad_s"])
        self.gyro_dev_samples = int(h["gyro_deviation_samples"])
        self.tilt_max = float(h["tilt_max_rad"])
        fb = cfg["fallback"]
        self.fb_cutoff_hz = float(fb["cutoff_hz"])
        self.fb_gyro_weight = float(fb["gyro_weight"])
        self._pretrained = net.copy()
        self.net = net
        n_layers = net.n_layers
        self._lr_w = per_layer(cfg["learning_rates"], n_layers, source, "observer.learning_rates",
                               cfg["learning_rate_hidden"], cfg["learning_rate_output"])
        self._lr_b = per_layer(cfg["bias_learning_rates"], n_layers, source, "observer.bias_learning_rates",
                               cfg["bias_learning_rate_hidden"], cfg["bias_learning_rate_output"])
        self._rate_vecs: list[np.ndarray] = [np.empty(n + 1) for n in net.sizes[:-1]]
        self._rates_dt = -1.0
        self._disc_dt = -1.0
        self._disc = (0.0,) * 12
        self._disc_cache: dict[int, tuple[float, ...]] = {}
        self._x = np.empty(len(INPUT_NAMES))
        self.trips = 0
        self.rejected = 0
        self.reset((0.0, 0.0, 0.0))

    # Public API ------------------------------------------------------------------------------
    def reset(self, euler_rad: Sequence[float], rates_rad_s: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Start from these angles and rates with the pre-trained network; healthy."""
        self.net = self._pretrained.copy()
        self._ang = [float(v) for v in euler_rad]
        self._ang[2] = wrap_pi(self._ang[2])
        self._w = [float(v) for v in rates_rad_s]
        self._y_prev = list(self._ang)
        self._tau_f = [0.0, 0.0, 0.0]
        self._thr_f = self.hover_thrust_n
        self._g = (0.0, 0.0, 0.0)
        self._e_norm = 0.0
        self._fb_prev_ang: list[float] | None = None
        self._fb_rates = list(self._w)
        self._gyro_lp: list[float] | None = None
        self._dev_count = 0
        self.healthy = True
        self.reason = ""
        self._norms = self.net.layer_norms()

    def recover(self) -> None:
        """Explicit recovery after a trip: the network back to its pre-trained weights, the
        observer state from the fallback estimate; healthy again. Never called internally."""
        ang = list(self._fb_prev_ang) if self._fb_prev_ang is not None else list(self._ang)
        rates = list(self._fb_rates)
        keep = (self.trips, self.rejected, self._tau_f, self._thr_f, self._gyro_lp, self._fb_prev_ang)
        self.reset(ang, rates)
        self.trips, self.rejected, self._tau_f, self._thr_f, self._gyro_lp, self._fb_prev_ang = keep

    def update(self, dt_s: float, euler_meas_rad: Sequence[float], gyro_rad_s: Sequence[float] | None,
               torque_nm: Sequence[float], landed: bool = False, thrust_n: float | None = None) -> RateEstimate:
        """One observer step of ``dt_s`` with the angles measured now, the gyro (for the
        health monitor and the fallback; may be None) and the torque applied over the last
        step. Never raises on bad numbers: a non-finite sample is rejected and counted.

        ``landed``: the vehicle is on the ground (the caller's land detector, e.g. PX4's
        landed state). The observer's free-body model does not hold there — the ground
        takes the torque — so it is held at the measurement (angles measured, rates from
        the fallback filter), Ĝ is not integrated, the weights do not adapt and the health
        checks that compare with the model are off; it starts from there at lift-off.

        ``thrust_n``: the collective thrust commanded with ``torque_nm`` (as the mixer
        realises it, see :func:`realised_wrench`); None → the vehicle's weight."""
        y0, y1, y2 = euler_meas_rad
        if not (dt_s > 0.0 and math.isfinite(dt_s) and math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2)):
            self.rejected += 1
            return self._estimate()
        t0, t1, t2 = torque_nm
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
            self.rejected += 1
            t0 = t1 = t2 = 0.0
        tn = self.hover_thrust_n if thrust_n is None or not math.isfinite(thrust_n) else float(thrust_n)
        if gyro_rad_s is not None and not all(math.isfinite(v) for v in gyro_rad_s):
            gyro_rad_s = None

        # Applied torque through the actuators' lag: what acts on the body, not what was
        # asked. The network sees the value at mid-step, so Ĝ stands for the step's mean.
        tf = self._tau_f
        lag = self.torque_lag_s
        if lag > 0.0:
            kf = 1.0 - math.exp(-dt_s / lag)
            kh = 1.0 - math.exp(-0.5 * dt_s / lag)
            m0 = tf[0] + kh * (t0 - tf[0]); m1 = tf[1] + kh * (t1 - tf[1]); m2 = tf[2] + kh * (t2 - tf[2])
            tf[0] += kf * (t0 - tf[0]); tf[1] += kf * (t1 - tf[1]); tf[2] += kf * (t2 - tf[2])
            mt = self._thr_f + kh * (tn - self._thr_f)
            self._thr_f += kf * (tn - self._thr_f)
        else:
            m0, m1, m2, mt = t0, t1, t2, tn
            tf[0], tf[1], tf[2] = t0, t1, t2
            self._thr_f = tn

        self._update_fallback(dt_s, y0, y1, y2, gyro_rad_s)
        if not self.healthy:
            return self._estimate()
        if landed:
            fr = self._fb_rates
            a, w, yp = self._ang, self._w, self._y_prev
            a[0], a[1], a[2] = y0, y1, wrap_pi(y2)
            w[0], w[1], w[2] = fr[0], fr[1], fr[2]
            yp[0], yp[1], yp[2] = y0, y1, y2
            self._g = (0.0, 0.0, 0.0)
            self._e_norm = 0.0
            self._dev_count = 0
            return self._estimate()

        a, w, yp = self._ang, self._w, self._y_prev
        # Network (spec §5 [reading]): measured roll/pitch and estimated rates at the step's
        # start, the applied torque (see INPUT_NAMES).
        x = self._x
        x[0] = yp[0]; x[1] = yp[1]; x[2] = w[0]; x[3] = w[1]; x[4] = w[2]
        x[5] = m0; x[6] = m1; x[7] = m2
        x[8] = t0 - m0; x[9] = t1 - m1; x[10] = t2 - m2
        x[11] = mt; x[12] = tn - mt
        g = self.net.forward(x)
        gm = self.g_max
        g0 = min(gm, max(-gm, float(g[0])))
        g1 = min(gm, max(-gm, float(g[1])))
        g2 = min(gm, max(-gm, float(g[2])))

        # Exact step of the linear part from the previous sample to this one: the measured
        # angle first-order held (linear between the two samples), Ĝ and the kinematic
        # coupling R_W ω̂ − ω̂ zero-order held. Angles relative to â so that ψ wraps once.
        if dt_s != self._disc_dt:
            self._discretise(dt_s)
        f00, f01, f10, f11, p00, p01, p10, p11, q00, q01, q10, q11 = self._disc
        kr = euler_rates(a[0], a[1], w[0], w[1], w[2])
        gam, bet = self.gamma, self.beta
        g3 = (g0, g1, g2)
        ynew = (y0, y1, y2)
        for i in range(3):
            ai, wi = a[i], w[i]
            ys = ai + (wrap_pi(yp[i] - ai) if i == 2 else yp[i] - ai)
            ye = ys + (wrap_pi(ynew[i] - yp[i]) if i == 2 else ynew[i] - yp[i])
            dy = ye - ys
            u0 = gam * ys + (kr[i] - wi)
            u1 = bet * ys + g3[i]
            du0 = gam * dy
            du1 = bet * dy
            a[i] = f00 * ai + f01 * wi + p00 * u0 + p01 * u1 + q00 * du0 + q01 * du1
            w[i] = f10 * ai + f11 * wi + p10 * u0 + p11 * u1 + q10 * du0 + q11 * du1
        a[2] = wrap_pi(a[2])
        yp[0], yp[1], yp[2] = y0, y1, y2
        self._g = g3
        # Output error at this sample (a posteriori), the e_y of the adaptation law.
        e0 = y0 - a[0]
        e1 = y1 - a[1]
        e2 = wrap_pi(y2 - a[2])
        e_norm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        self._e_norm = e_norm

        if self.adapt_enabled:
            # δ_L = −(C H⁻¹ B)ᵀ e_y = e_y / β  (negative gradient of ½‖e_y‖² w.r.t. Ĝ)
            inv_b = -output_sensitivity(gam, bet)
            delta = np.array((e0 * inv_b, e1 * inv_b, e2 * inv_b))
            if dt_s != self._rates_dt:
                self._set_rates(dt_s)
            self.net.adapt(delta, self._rate_vecs, math.exp(-dt_s * self.upsilon * e_norm),
                           self.adapt_normalise)

        self._check_health(gyro_rad_s)
        return self._estimate()

    def signals(self) -> dict[str, float]:
        """Floats for the flight log: Ĝ, per-layer weight norms, ‖e_y‖, health."""
        s = {
            "obs_healthy": 1.0 if self.healthy else 0.0,
            "obs_trips": float(self.trips),
            "obs_rejected": float(self.rejected),
            "obs_e_y_norm_rad": self._e_norm,
            "obs_g_hat_p_rad_s2": self._g[0],
            "obs_g_hat_q_rad_s2": self._g[1],
            "obs_g_hat_r_rad_s2": self._g[2],
        }
        for i, n in enumerate(self._norms):
            s[f"obs_w_norm_{i}"] = n
        return s

    @property
    def weight_norms(self) -> list[float]:
        return list(self._norms)

    @property
    def g_hat(self) -> Vec3:
        return self._g

    @property
    def fallback_rates(self) -> Vec3:
        return (self._fb_rates[0], self._fb_rates[1], self._fb_rates[2])

    # Internals -------------------------------------------------------------------------------
    def _estimate(self) -> RateEstimate:
        if self.healthy:
            a, w = self._ang, self._w
            return RateEstimate((a[0], a[1], a[2]), (w[0], w[1], w[2]), True)
        ang = self._fb_prev_ang if self._fb_prev_ang is not None else self._ang
        f = self._fb_rates
        return RateEstimate((ang[0], ang[1], ang[2]), (f[0], f[1], f[2]), False, self.reason)

    def _discretise(self, dt_s: float) -> None:
        # Sample intervals come from timestamps (ms or µs on MAVLink, float sums in-process),
        # so the same nominal 4 ms arrives as many floats a few ulp apart: discretise for dt
        # rounded to the microsecond and keep the few distinct ones (a recomputation costs
        # as much as an observer step).
        key = max(1, round(dt_s * 1e6))
        disc = self._disc_cache.get(key)
        if disc is None:
            phi, psi, q = discretise(self.gamma, self.beta, key * 1e-6)
            disc = tuple(float(v) for v in (*phi.ravel(), *psi.ravel(), *q.ravel()))
            if len(self._disc_cache) < 256:
                self._disc_cache[key] = disc
        self._disc = disc
        self._disc_dt = dt_s

    def _set_rates(self, dt_s: float) -> None:
        for vec, lw, lb in zip(self._rate_vecs, self._lr_w, self._lr_b):
            vec[:-1] = dt_s * lw
            vec[-1] = dt_s * lb
        self._rates_dt = dt_s

    def _update_fallback(self, dt_s: float, y0: float, y1: float, y2: float, gyro: Sequence[float] | None) -> None:
        prev = self._fb_prev_ang
        if prev is None:
            d_rates = tuple(self._fb_rates)
        else:
            d_rates = body_rates_from_euler_rates(y0, y1, (y0 - prev[0]) / dt_s, (y1 - prev[1]) / dt_s,
                                                  wrap_pi(y2 - prev[2]) / dt_s)
        self._fb_prev_ang = [y0, y1, y2]
        k = 1.0 - math.exp(-2.0 * math.pi * self.fb_cutoff_hz * dt_s)
        f = self._fb_rates
        if gyro is not None:
            wg = self.fb_gyro_weight
            gl = self._gyro_lp
            if gl is None:
                self._gyro_lp = [float(gyro[0]), float(gyro[1]), float(gyro[2])]
            else:
                for i in range(3):
                    gl[i] += k * (gyro[i] - gl[i])
            raw = [wg * gyro[i] + (1.0 - wg) * d_rates[i] for i in range(3)]
        else:
            raw = d_rates
        for i in range(3):
            f[i] += k * (raw[i] - f[i])

    def _trip(self, reason: str) -> None:
        self.healthy = False
        self.reason = reason
        self.trips += 1

    def _check_health(self, gyro: Sequence[float] | None) -> None:
        a, w, g = self._ang, self._w, self._g
        if not all(math.isfinite(v) for v in (a[0], a[1], a[2], w[0], w[1], w[2], g[0], g[1], g[2])):
            self._trip("non-finite observer state")
            return
        norms = self.net.layer_norms()
        self._norms = norms
        for i, n in enumerate(norms):
            if not math.isfinite(n):
                self._trip(f"non-finite weights in layer {i}")
                return
            if n > self.weight_norm_max:
                self._trip(f"layer {i} weight norm {n:.3g} > {self.weight_norm_max:.3g}")
                return
        if abs(a[1]) > self.tilt_max:
            self._trip(f"|theta_hat| {abs(a[1]):.3f} rad > {self.tilt_max:.3f} (Euler singularity)")
            return
        gl = self._gyro_lp
        if gl is not None and gyro is not None:
            d0, d1, d2 = w[0] - gl[0], w[1] - gl[1], w[2] - gl[2]
            dev = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if dev > self.gyro_dev_max:
                self._dev_count += 1
                if self._dev_count >= self.gyro_dev_samples:
                    self._trip(f"rate estimate {dev:.3g} rad/s from the gyro for {self._dev_count} samples")
            else:
                self._dev_count = 0


def realised_wrench(mixer, thrust_n: float, torque_nm: Sequence[float]) -> tuple[float, Vec3]:
    """The collective thrust and body torque the X mixer actually asks the rotors for when a
    controller commands (thrust_n, torque_nm): PX4's desaturation
    (companion.mixer.Mixer.motor_commands) gives way on yaw first, then on thrust, so under
    saturation this differs from the command. It is what the observer's ``torque_nm`` and
    ``thrust_n`` should be (the training data are made the same way, from motor commands)."""
    thrust_norm, torque_norm = mixer.normalise(thrust_n, torque_nm)
    u = mixer.motor_commands(thrust_norm, torque_norm)
    t_r, tq = mixer.controls_from_commands(u)
    tm = mixer.torque_max_nm
    return t_r * mixer.thrust_max_n, (tq[0] * tm[0], tq[1] * tm[1], tq[2] * tm[2])
