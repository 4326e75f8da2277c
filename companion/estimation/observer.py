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

import functools
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .. import jit
from . import kernels as K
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


@functools.lru_cache(maxsize=1024)
def discretisation(gamma: float, beta: float, dt_s: float) -> tuple[float, ...]:
    """:func:`discretise` as the kernels read it, Φ, Ψ, Q row-major (12 floats), for dt rounded
    to the microsecond. Sample intervals come from timestamps (ms or µs on MAVLink, float sums
    in-process), so the same nominal 4 ms arrives as many floats a few ulp apart: they share one."""
    key = max(1, round(dt_s * 1e6))
    phi, psi, q = discretise(gamma, beta, key * 1e-6)
    return tuple(float(v) for v in (*phi.ravel(), *psi.ravel(), *q.ravel()))


class NNObserver:
    """MLNN / single-layer NN Luenberger rate observer (the brief's ``RateObserver``): one
    vehicle's row of the kernels' buffers (companion.estimation.kernels) and its step.

    ``backend``: "compiled" or "interpreted" (the same kernels run by CPython), see
    companion.jit.resolve_backend."""

    def __init__(self, net: Mlp, config: dict[str, Any] | None = None, *, variant: str = "mlnn",
                 torque_lag_s: float = 0.0, hover_thrust_n: float = 0.0, source: str = "<observer>",
                 model_info: dict | None = None, backend: str | None = None):
        cfg = observer_config(config, source)
        if net.n_in != len(INPUT_NAMES) or net.n_out != 3:
            raise ValueError(f"network has {net.n_in} inputs / {net.n_out} outputs; the observer needs "
                             f"{len(INPUT_NAMES)} / 3")
        self.backend = jit.resolve_backend(backend)
        self._step = jit.select(K.observer_step, self.backend)
        self._reset_kernel = jit.select(K.observer_reset, self.backend)
        self._recover_kernel = jit.select(K.observer_recover, self.backend)
        self._estimate_kernel = jit.select(K._write_estimate, self.backend)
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
        n_layers = net.n_layers
        self._lr_w = per_layer(cfg["learning_rates"], n_layers, source, "observer.learning_rates",
                               cfg["learning_rate_hidden"], cfg["learning_rate_output"])
        self._lr_b = per_layer(cfg["bias_learning_rates"], n_layers, source, "observer.bias_learning_rates",
                               cfg["bias_learning_rate_hidden"], cfg["bias_learning_rate_output"])

        self._meta, length = K.layout(net.sizes)
        self._buf = np.zeros((1, length))
        self._row = self._buf[0]
        sl = self.row_slices(self._meta, self._row)
        self._st, self._norms = sl[K.R_ST], sl[K.R_NORMS]
        self._est = self._st[K.S_EST:K.S_HEALTHY + 1]
        self._disc, self._rates, self._lr = sl[K.R_DISC], sl[K.R_RATES], sl[K.R_LR]
        p = sl[K.R_PAR]
        p[K.P_GAMMA], p[K.P_BETA], p[K.P_UPSILON], p[K.P_GMAX] = self.gamma, self.beta, self.upsilon, self.g_max
        p[K.P_LAG], p[K.P_HOVER], p[K.P_WNMAX], p[K.P_DEVMAX] = (self.torque_lag_s, self.hover_thrust_n,
                                                              self.weight_norm_max, self.gyro_dev_max)
        p[K.P_DEVSAMPLES], p[K.P_TILTMAX] = self.gyro_dev_samples, self.tilt_max
        p[K.P_FBCUT], p[K.P_FBGW] = self.fb_cutoff_hz, self.fb_gyro_weight
        p[K.P_ADAPT], p[K.P_NORMALISE] = float(self.adapt_enabled), float(self.adapt_normalise)
        sl[K.R_NRM][:] = net.normalisation
        o = 0
        for n, lw, lb in zip(net.sizes[:-1], self._lr_w, self._lr_b):
            self._lr[o:o + n] = lw
            self._lr[o + n] = lb
            o += n + 1
        #: the pre-trained network (its weights the row's, what reset() starts from)
        self._pretrained = net.copy()
        self._pretrained.bind(sl[K.R_W0])
        #: the network the step adapts (weights and activations: views into the row)
        self.net = net
        net.bind(sl[K.R_W], sl[K.R_A])
        self._dt = -1.0
        self._reason = ""
        self.reset((0.0, 0.0, 0.0))

    @staticmethod
    def row_slices(meta: np.ndarray, row: np.ndarray) -> list[np.ndarray]:
        """The slices of one vehicle's row (kernels.R_* order), as views."""
        o = meta[int(meta[0]) + 2:].tolist()
        return [row[a:b] for a, b in zip(o[:-1], o[1:])]

    # Public API ------------------------------------------------------------------------------
    def reset(self, euler_rad: Sequence[float], rates_rad_s: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Start from these angles and rates with the pre-trained network; healthy."""
        e0, e1, e2 = (float(v) for v in euler_rad)
        r0, r1, r2 = (float(v) for v in rates_rad_s)
        self._reset_kernel(self._row, self._meta, e0, e1, e2, r0, r1, r2)
        self._reason = ""

    def shift_heading(self, step_rad: float) -> None:
        """The attitude estimator's heading stepped by ``step_rad`` (a reset, not a turn): the
        observer's heading states move with it (its estimate, the previous measurements of the
        observer and of its fallback), so the step is not taken for a yaw rate. Without it
        PX4 SIH's 68 deg EKF2 heading reset in flight read as 6.7 rad/s and tripped the observer."""
        st = self._st
        for i in (K.S_ANG + 2, K.S_YPREV + 2, K.S_FBPREV + 2, K.S_EST + 2):
            st[i] = math.remainder(float(st[i]) + step_rad, 2.0 * math.pi)

    def recover(self) -> None:
        """Explicit recovery after a trip: the network back to its pre-trained weights, the
        observer state from the fallback estimate; healthy again. Never called internally."""
        self._recover_kernel(self._row, self._meta)
        self._reason = ""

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
        t0, t1, t2 = torque_nm
        if gyro_rad_s is None:
            has_gyro, gx, gy, gz = False, 0.0, 0.0, 0.0
        else:
            has_gyro = True
            gx, gy, gz = gyro_rad_s
        tn = math.nan if thrust_n is None else thrust_n
        if dt_s != self._dt:
            self._prepare(dt_s)
        status = self._step(self._row, self._meta, bool(landed), dt_s, y0, y1, y2, has_gyro, gx, gy, gz,
                            t0, t1, t2, tn)
        if status >= K.TRIP_STATE:
            st = self._st
            self._reason = K.trip_reason(status, int(st[K.S_TRIP_LAYER]), float(st[K.S_INFO]), st[K.S_DEVCOUNT],
                                         self.weight_norm_max, self.tilt_max)
        v = self._est.tolist()
        return _rate_estimate((v[0], v[1], v[2]), (v[3], v[4], v[5]), v[6] != 0.0, "" if v[6] else self._reason)

    @property
    def healthy(self) -> bool:
        return bool(self._st[K.S_HEALTHY])

    @property
    def reason(self) -> str:
        """Why the health monitor tripped ("" while healthy)."""
        return "" if self._st[K.S_HEALTHY] else self._reason

    @property
    def trips(self) -> int:
        return int(self._st[K.S_TRIPS])

    @property
    def rejected(self) -> int:
        return int(self._st[K.S_REJECTED])

    def signals(self) -> dict[str, float]:
        """Floats for the flight log: Ĝ, per-layer weight norms, ‖e_y‖, health."""
        return self.signals_deferred()()

    def signals_deferred(self) -> functools.partial[dict[str, float]]:
        """:meth:`signals` of this step, made later: this step's numbers are copied now (two
        small lists), the dict is built when called. The compiled NDI-FTSMC logs through it,
        so a cycle does not build a dict the log formats only after the setpoint is sent."""
        st = self._st
        return functools.partial(_signals_dict, st[K.S_G:K.S_ENORM + 1].tolist(),
                                 st[K.S_HEALTHY:K.S_REJECTED + 1].tolist(), self._norms.tolist())

    @property
    def weight_norms(self) -> list[float]:
        """Each layer's Frobenius norm of [W | b] at the last healthy step (or the reset)."""
        return self._norms.tolist()

    @property
    def g_hat(self) -> Vec3:
        g = self._st[K.S_G:K.S_G + 3].tolist()
        return (g[0], g[1], g[2])

    @property
    def fallback_rates(self) -> Vec3:
        f = self._st[K.S_FBRATES:K.S_FBRATES + 3].tolist()
        return (f[0], f[1], f[2])

    # Internals -------------------------------------------------------------------------------
    def _prepare(self, dt_s: float) -> None:
        # the discretisation and the learning rates × dt change only with dt
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            return                         # the step rejects it
        self._disc[:] = discretisation(self.gamma, self.beta, dt_s)
        np.multiply(dt_s, self._lr, out=self._rates)
        self._dt = dt_s

    def _trip(self, reason: str) -> None:
        """Trip the health monitor from outside (a test, a tuner flying on the fallback)."""
        st = self._st
        if st[K.S_HEALTHY]:
            st[K.S_HEALTHY] = 0.0
            st[K.S_TRIPS] += 1.0
            st[K.S_TRIP] = K.TRIP_EXTERNAL
            self._estimate_kernel(st)
        self._reason = reason


def _signals_dict(g_e: list[float], counts: list[float], norms: list[float]) -> dict[str, float]:
    # NNObserver.signals from copied numbers: g_e Ĝ and ‖e_y‖ (S_G..S_ENORM), counts healthy,
    # trips, rejected (S_HEALTHY..S_REJECTED)
    s = {
        "obs_healthy": 1.0 if counts[0] else 0.0,
        "obs_trips": counts[1],
        "obs_rejected": counts[2],
        "obs_e_y_norm_rad": g_e[3],
        "obs_g_hat_p_rad_s2": g_e[0],
        "obs_g_hat_q_rad_s2": g_e[1],
        "obs_g_hat_r_rad_s2": g_e[2],
    }
    for i, n in enumerate(norms):
        s[f"obs_w_norm_{i}"] = n
    return s


def _rate_estimate(euler: Vec3, rates: Vec3, healthy: bool, reason: str) -> RateEstimate:
    """RateEstimate(euler, rates, healthy, reason), the same object: a frozen dataclass's
    __init__ sets each field through object.__setattr__ (1.3 µs, as long as the kernel's
    arithmetic); filling its __dict__ directly takes a third of that."""
    e = object.__new__(RateEstimate)
    e.__dict__.update(euler_rad=euler, rates_frd_rad_s=rates, healthy=healthy, reason=reason)
    return e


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
