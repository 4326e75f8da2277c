"""The observer step fused into one compiled kernel (numba): the same numbers as
:class:`~companion.estimation.observer.NNObserver`, the reference and the specification,
at a fraction of its cost (docs/performance.md, "Control cycle").

Why: one reference step is ~40 numpy calls of ~1 µs each (forward, back-propagation, the
weight update, the layer norms) plus ~150 lines of interpreted float arithmetic; on this
machine that was 65–95 µs median, most of a 250 Hz cycle's budget and too much for 1 kHz.
Here the whole step — input checks, the actuator lag, the fallback filter, the network's
forward pass, the exact per-axis step, the modified back-propagation with e-modification and
the health checks — is one call into machine code over preallocated flat buffers.

Layout. Every layer's augmented matrix ``[W | b]`` lives in one flat float64 buffer
(``_wflat``) and every layer input ``[h; 1]`` in another (``_aflat``); the network object's
``Wa`` and ``_a`` arrays are *views* into them, so ``obs.net`` (its norms, copies, a test that
writes a NaN into a weight) sees exactly what the kernel sees. The rest of the observer's
state is one float64 vector (``_st``, slots below).

Equivalence with the reference (tests/test_observer_fused.py): the kernel does the same
floating-point operations in the same order, except that numpy's BLAS sums the matrix-vector
products and the norms in another order; measured differences are ~1e-16 relative per step.
The trip messages are formatted here, in Python, from the code and value the kernel returns.

Compilation: explicit signatures and ``cache=True``, so the kernel is compiled once per
machine (a few seconds, into ``__pycache__``) and loaded from the cache afterwards; building
the first observer in a process costs the load (~0.2 s), never the first control cycle.
Without numba (``import numba`` fails) :func:`fused_available` is False and the factories
build the reference observer instead. Where the cache cannot be written, see companion/jit.py.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .. import jit
from .network import Mlp
from .observer import NNObserver, RateEstimate

# Slots of the state vector _st.
S_ANG = 0          # Θ̂ (3)
S_W = 3            # ω̂ (3)
S_YPREV = 6        # the previous measured angles (3)
S_TAUF = 9         # the torque through the actuator lag (3)
S_THRF = 12        # the thrust through the actuator lag
S_G = 13           # Ĝ (3)
S_ENORM = 16       # ‖e_y‖
S_FBPREV = 17      # the fallback's previous angles (3) ...
S_FBPREV_OK = 20   # ... 1.0 once it has some
S_FBRATES = 21     # the fallback's rate estimate (3)
S_GYROLP = 24      # the low-passed gyro of the health check (3) ...
S_GYROLP_OK = 27   # ... 1.0 once it has some
S_DEVCOUNT = 28    # consecutive samples far from the gyro
S_INFO = 29        # the value a trip reports (a norm, an angle, a deviation)
N_STATE = 30

# Slots of the parameter vector _par.
P_GAMMA, P_BETA, P_UPSILON, P_GMAX, P_LAG, P_HOVER, P_WNMAX, P_DEVMAX, P_DEVSAMPLES, P_TILTMAX, \
    P_FBCUT, P_FBGW, P_ADAPT, P_NORMALISE = range(14)
N_PAR = 14

# What the kernel returns (status); the trips carry a layer index and/or _st[S_INFO].
OK = 0              # the healthy path ran
REJECTED = 1        # dt or an angle not usable: nothing changed
UNHEALTHY = 2       # already tripped: only the fallback ran
LANDED = 3          # held at the measurement
TRIP_STATE = 10     # non-finite observer state
TRIP_WEIGHTS = 11   # non-finite weights in a layer
TRIP_NORM = 12      # a layer's norm above the bound
TRIP_TILT = 13      # |θ̂| above the bound
TRIP_GYRO = 14      # ω̂ far from the gyro for too long

_TWO_PI = 2.0 * math.pi


def fused_available() -> bool:
    """Whether the compiled kernel can be used here (numba importable)."""
    return jit.available()


def _wrap(a):
    # companion.frames.wrap_pi, the same operations ((a + π) mod 2π − π, Python's modulo)
    return (a + math.pi) % _TWO_PI - math.pi


def _clip_py(v, gm):
    # min(gm, max(−gm, v)) with Python's semantics, NaN included (max(−gm, nan) is −gm)
    lo = v if v > -gm else -gm   # noqa: FURB136 - not max(): numba's max(−gm, nan) is nan
    return lo if lo < gm else gm  # noqa: FURB136


def _observer_step(buf, meta, healthy, landed, dt, y0, y1, y2, has_gyro, gx, gy, gz, t0, t1, t2, tn):
    """One NNObserver.update (the reference, observer.py) on flat buffers; returns
    (status, layer, rejected_increment). Comments name the reference's steps.

    All the float buffers are slices of one array ``buf`` and the layer sizes and the slices'
    offsets are in ``meta`` = [n_layers, sizes…, offsets…] (FusedNNObserver._setup_buffers):
    two array arguments instead of ten, because numba's dispatcher costs ~0.15 µs per array."""
    nl = meta[0]
    lay = meta[1:nl + 2]
    o = meta[nl + 2:]
    st = buf[o[0]:o[1]]
    par = buf[o[1]:o[2]]
    disc = buf[o[2]:o[3]]
    nrm = buf[o[3]:o[4]]
    norms = buf[o[4]:o[5]]
    wflat = buf[o[5]:o[6]]
    aflat = buf[o[6]:o[7]]
    rflat = buf[o[7]:o[8]]
    dflat = buf[o[8]:o[9]]
    rej = 0
    if not (dt > 0.0 and math.isfinite(dt) and math.isfinite(y0) and math.isfinite(y1) and math.isfinite(y2)):
        return REJECTED, -1, 1
    if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
        rej = 1
        t0 = 0.0
        t1 = 0.0
        t2 = 0.0
    if not math.isfinite(tn):
        tn = par[P_HOVER]
    if has_gyro and not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(gz)):
        has_gyro = False

    # Actuator lag: the network sees the torque and thrust at mid-step.
    lag = par[P_LAG]
    if lag > 0.0:
        kf = 1.0 - math.exp(-dt / lag)
        kh = 1.0 - math.exp(-0.5 * dt / lag)
        f0 = st[S_TAUF]
        f1 = st[S_TAUF + 1]
        f2 = st[S_TAUF + 2]
        m0 = f0 + kh * (t0 - f0)
        m1 = f1 + kh * (t1 - f1)
        m2 = f2 + kh * (t2 - f2)
        st[S_TAUF] = f0 + kf * (t0 - f0)
        st[S_TAUF + 1] = f1 + kf * (t1 - f1)
        st[S_TAUF + 2] = f2 + kf * (t2 - f2)
        fth = st[S_THRF]
        mt = fth + kh * (tn - fth)
        st[S_THRF] = fth + kf * (tn - fth)
    else:
        m0 = t0
        m1 = t1
        m2 = t2
        mt = tn
        st[S_TAUF] = t0
        st[S_TAUF + 1] = t1
        st[S_TAUF + 2] = t2
        st[S_THRF] = tn

    # Fallback (_update_fallback): measured angle rates through R_W⁻¹, blended with the gyro.
    if st[S_FBPREV_OK] == 0.0:
        d0 = st[S_FBRATES]
        d1 = st[S_FBRATES + 1]
        d2 = st[S_FBRATES + 2]
    else:
        dphi = (y0 - st[S_FBPREV]) / dt
        dth = (y1 - st[S_FBPREV + 1]) / dt
        dpsi = _wrap(y2 - st[S_FBPREV + 2]) / dt
        sf = math.sin(y0)
        cf = math.cos(y0)
        sth = math.sin(y1)
        cth = math.cos(y1)
        d0 = dphi - sth * dpsi
        d1 = cf * dth + sf * cth * dpsi
        d2 = -sf * dth + cf * cth * dpsi
    st[S_FBPREV] = y0
    st[S_FBPREV + 1] = y1
    st[S_FBPREV + 2] = y2
    st[S_FBPREV_OK] = 1.0
    k = 1.0 - math.exp(-2.0 * math.pi * par[P_FBCUT] * dt)
    if has_gyro:
        wg = par[P_FBGW]
        if st[S_GYROLP_OK] == 0.0:
            st[S_GYROLP] = gx
            st[S_GYROLP + 1] = gy
            st[S_GYROLP + 2] = gz
            st[S_GYROLP_OK] = 1.0
        else:
            st[S_GYROLP] += k * (gx - st[S_GYROLP])
            st[S_GYROLP + 1] += k * (gy - st[S_GYROLP + 1])
            st[S_GYROLP + 2] += k * (gz - st[S_GYROLP + 2])
        r0 = wg * gx + (1.0 - wg) * d0
        r1 = wg * gy + (1.0 - wg) * d1
        r2 = wg * gz + (1.0 - wg) * d2
    else:
        r0 = d0
        r1 = d1
        r2 = d2
    st[S_FBRATES] += k * (r0 - st[S_FBRATES])
    st[S_FBRATES + 1] += k * (r1 - st[S_FBRATES + 1])
    st[S_FBRATES + 2] += k * (r2 - st[S_FBRATES + 2])
    if not healthy:
        return UNHEALTHY, -1, rej
    if landed:
        st[S_ANG] = y0
        st[S_ANG + 1] = y1
        st[S_ANG + 2] = _wrap(y2)
        st[S_W] = st[S_FBRATES]
        st[S_W + 1] = st[S_FBRATES + 1]
        st[S_W + 2] = st[S_FBRATES + 2]
        st[S_YPREV] = y0
        st[S_YPREV + 1] = y1
        st[S_YPREV + 2] = y2
        st[S_G] = 0.0
        st[S_G + 1] = 0.0
        st[S_G + 2] = 0.0
        st[S_ENORM] = 0.0
        st[S_DEVCOUNT] = 0.0
        return LANDED, -1, rej

    # Network input (INPUT_NAMES), normalised: nrm = [in_mean | 1/in_scale | out_mean | out_scale].
    n_layers = lay.size - 1
    n_in = lay[0]
    n_out = lay[n_layers]
    x = (st[S_YPREV], st[S_YPREV + 1], st[S_W], st[S_W + 1], st[S_W + 2], m0, m1, m2,
         t0 - m0, t1 - m1, t2 - m2, mt, tn - mt)
    for j in range(n_in):
        aflat[j] = (x[j] - nrm[j]) * nrm[n_in + j]
    # Forward pass (Mlp.forward): sigmoid hidden layers, linear output.
    wo = 0
    ao = 0
    for li in range(n_layers):
        fan_in = lay[li] + 1
        fan_out = lay[li + 1]
        an = ao + fan_in
        for r in range(fan_out):
            acc = 0.0
            row = wo + r * fan_in
            for c in range(fan_in):
                acc += wflat[row + c] * aflat[ao + c]
            if li < n_layers - 1:
                aflat[an + r] = 1.0 / (math.exp(-acc) + 1.0)
            else:
                dflat[r] = acc          # the raw output y_net, for the moment
        wo += fan_out * fan_in
        ao = an
    gm = par[P_GMAX]
    on = 2 * n_in
    g0 = _clip_py(dflat[0] * nrm[on + n_out] + nrm[on], gm)
    g1 = _clip_py(dflat[1] * nrm[on + n_out + 1] + nrm[on + 1], gm)
    g2 = _clip_py(dflat[2] * nrm[on + n_out + 2] + nrm[on + 2], gm)

    # Exact step of the linear part (the reference's loop over the three axes).
    a0 = st[S_ANG]
    a1 = st[S_ANG + 1]
    w0 = st[S_W]
    w1 = st[S_W + 1]
    w2 = st[S_W + 2]
    sfa = math.sin(a0)
    cfa = math.cos(a0)
    cta = math.cos(a1)
    tta = math.tan(a1)
    qs = w1 * sfa + w2 * cfa
    kr0 = w0 + tta * qs
    kr1 = w1 * cfa - w2 * sfa
    kr2 = qs / cta
    gam = par[P_GAMMA]
    bet = par[P_BETA]
    f00 = disc[0]
    f01 = disc[1]
    f10 = disc[2]
    f11 = disc[3]
    p00 = disc[4]
    p01 = disc[5]
    p10 = disc[6]
    p11 = disc[7]
    q00 = disc[8]
    q01 = disc[9]
    q10 = disc[10]
    q11 = disc[11]
    for i in range(3):
        ai = st[S_ANG + i]
        wi = st[S_W + i]
        ypi = st[S_YPREV + i]
        yni = y0 if i == 0 else (y1 if i == 1 else y2)
        gi = g0 if i == 0 else (g1 if i == 1 else g2)
        kri = kr0 if i == 0 else (kr1 if i == 1 else kr2)
        if i == 2:
            ys = ai + _wrap(ypi - ai)
            ye = ys + _wrap(yni - ypi)
        else:
            ys = ai + (ypi - ai)
            ye = ys + (yni - ypi)
        dy = ye - ys
        u0 = gam * ys + (kri - wi)
        u1 = bet * ys + gi
        du0 = gam * dy
        du1 = bet * dy
        st[S_ANG + i] = f00 * ai + f01 * wi + p00 * u0 + p01 * u1 + q00 * du0 + q01 * du1
        st[S_W + i] = f10 * ai + f11 * wi + p10 * u0 + p11 * u1 + q10 * du0 + q11 * du1
    st[S_ANG + 2] = _wrap(st[S_ANG + 2])
    st[S_YPREV] = y0
    st[S_YPREV + 1] = y1
    st[S_YPREV + 2] = y2
    st[S_G] = g0
    st[S_G + 1] = g1
    st[S_G + 2] = g2
    e0 = y0 - st[S_ANG]
    e1 = y1 - st[S_ANG + 1]
    e2 = _wrap(y2 - st[S_ANG + 2])
    e_norm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    st[S_ENORM] = e_norm

    if par[P_ADAPT] != 0.0:
        # Modified back-propagation with e-modification (Mlp.adapt): δ_L = e_y/β ⊙ out_scale,
        # δ_{i−1} = (W_iᵀ δ_i) ⊙ h(1 − h) with this step's weights, then every layer
        # Ŵ ← decay·Ŵ + δ (a ⊙ rates)ᵀ. dflat holds δ of the layer being updated at [0, fan_out)
        # and δ of the layer below at [dmax, dmax + fan_in − 1).
        inv_b = -(-1.0 / bet)
        decay = math.exp(-dt * par[P_UPSILON] * e_norm)
        dflat[0] = e0 * inv_b * nrm[on + n_out]
        dflat[1] = e1 * inv_b * nrm[on + n_out + 1]
        dflat[2] = e2 * inv_b * nrm[on + n_out + 2]
        dmax = dflat.size // 2
        normalise = par[P_NORMALISE] != 0.0
        # offsets of the last layer
        wo = 0
        ao = 0
        for li in range(n_layers - 1):
            wo += lay[li + 1] * (lay[li] + 1)
            ao += lay[li] + 1
        for li in range(n_layers - 1, -1, -1):
            fan_in = lay[li] + 1
            fan_out = lay[li + 1]
            if li > 0:
                for c in range(fan_in - 1):
                    acc = 0.0
                    for r in range(fan_out):
                        acc += wflat[wo + r * fan_in + c] * dflat[r]
                    h = aflat[ao + c]
                    dflat[dmax + c] = acc * ((1.0 - h) * h)
            scale = 1.0
            if normalise:
                ss = 0.0
                for c in range(fan_in):
                    ss += aflat[ao + c] * aflat[ao + c]
                scale = 1.0 / (1.0 + ss)
            for r in range(fan_out):
                dr = dflat[r]
                row = wo + r * fan_in
                for c in range(fan_in):
                    hs = aflat[ao + c] * rflat[ao + c]
                    if normalise:
                        hs *= scale
                    if decay != 1.0:
                        wflat[row + c] = wflat[row + c] * decay + dr * hs
                    else:
                        wflat[row + c] = wflat[row + c] + dr * hs
            if li > 0:
                for c in range(fan_in - 1):
                    dflat[c] = dflat[dmax + c]
                wo -= lay[li] * (lay[li - 1] + 1)
                ao -= lay[li - 1] + 1

    # Health (_check_health).
    for j in range(6):
        if not math.isfinite(st[j]):
            return TRIP_STATE, -1, rej
    if not (math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2)):
        return TRIP_STATE, -1, rej
    wo = 0
    for li in range(n_layers):
        nw = lay[li + 1] * (lay[li] + 1)
        ss = 0.0
        for j in range(wo, wo + nw):
            ss += wflat[j] * wflat[j]
        norms[li] = math.sqrt(ss)
        wo += nw
    for li in range(n_layers):
        nv = norms[li]
        if not math.isfinite(nv):
            return TRIP_WEIGHTS, li, rej
        if nv > par[P_WNMAX]:
            st[S_INFO] = nv
            return TRIP_NORM, li, rej
    if abs(st[S_ANG + 1]) > par[P_TILTMAX]:
        st[S_INFO] = abs(st[S_ANG + 1])
        return TRIP_TILT, -1, rej
    if st[S_GYROLP_OK] != 0.0 and has_gyro:
        dd0 = st[S_W] - st[S_GYROLP]
        dd1 = st[S_W + 1] - st[S_GYROLP + 1]
        dd2 = st[S_W + 2] - st[S_GYROLP + 2]
        dev = math.sqrt(dd0 * dd0 + dd1 * dd1 + dd2 * dd2)
        if dev > par[P_DEVMAX]:
            st[S_DEVCOUNT] += 1.0
            if st[S_DEVCOUNT] >= par[P_DEVSAMPLES]:
                st[S_INFO] = dev
                return TRIP_GYRO, -1, rej
        else:
            st[S_DEVCOUNT] = 0.0
    return OK, -1, rej


_SIGNATURE = ("Tuple((int64, int64, int64))(float64[::1], int64[::1], boolean, boolean, "
              "float64, float64, float64, float64, boolean, float64, float64, float64, "
              "float64, float64, float64, float64)")

if jit.available():  # numba is a dependency (pyproject.toml); without it the reference observer flies
    _wrap = jit.njit_cached("float64(float64)", inline="always")(_wrap)
    _clip_py = jit.njit_cached("float64(float64, float64)", inline="always")(_clip_py)
    _kernel = jit.njit_cached(_SIGNATURE)(_observer_step)
else:  # pragma: no cover
    _kernel = None


class FusedNNObserver(NNObserver):
    """:class:`NNObserver` with its step in the compiled kernel; same API, same numbers."""

    backend = "fused"
    _st: np.ndarray | None = None

    def __init__(self, net: Mlp, config: dict[str, Any] | None = None, **kwargs: Any):
        if _kernel is None:
            raise RuntimeError("the fused observer needs numba (pip install numba)")
        super().__init__(net, config, **kwargs)

    def _setup_buffers(self) -> None:
        net = self.net
        sizes = net.sizes
        n_layers = net.n_layers
        n_w = sum(w.size for w in net.Wa)
        n_a = sum(n + 1 for n in sizes[:-1])
        dmax = max(max(sizes[1:]), max(sizes[:-1]) + 1)
        # one float buffer: state | parameters | discretisation | normalisation | layer norms |
        # weights | activations | learning rates | deltas (see _observer_step)
        lengths = (N_STATE, N_PAR, 12, 2 * net.n_in + 2 * net.n_out, n_layers, n_w, n_a, n_a, 2 * dmax)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self._buf = np.zeros(int(offsets[-1]))
        self._meta = np.concatenate([[n_layers], sizes, offsets]).astype(np.int64)
        (self._st, self._par, self._disc_arr, self._nrm, self._norms_arr, self._wflat, self._aflat, self._rflat,
         self._dflat) = (self._buf[a:b] for a, b in itertools.pairwise(offsets))
        self._w_pretrained = np.concatenate([w.ravel() for w in self._pretrained.Wa])
        o = 0
        for i, w in enumerate(net.Wa):
            view = self._wflat[o:o + w.size].reshape(w.shape)
            view[:] = w
            net.Wa[i] = view
            o += w.size
        self._aflat[:] = 1.0
        o = 0
        for i, n in enumerate(sizes[:-1]):
            net._a[i] = self._aflat[o:o + n + 1]
            self._rate_vecs[i] = self._rflat[o:o + n + 1]
            o += n + 1
        self._nrm[:] = np.concatenate([net.in_mean, net._in_inv_scale, net.out_mean, net.out_scale])
        p = self._par
        p[P_GAMMA], p[P_BETA], p[P_UPSILON], p[P_GMAX] = self.gamma, self.beta, self.upsilon, self.g_max
        p[P_LAG], p[P_HOVER], p[P_WNMAX], p[P_DEVMAX] = self.torque_lag_s, self.hover_thrust_n, \
            self.weight_norm_max, self.gyro_dev_max
        p[P_DEVSAMPLES], p[P_TILTMAX] = self.gyro_dev_samples, self.tilt_max
        p[P_FBCUT], p[P_FBGW] = self.fb_cutoff_hz, self.fb_gyro_weight
        p[P_ADAPT], p[P_NORMALISE] = float(self.adapt_enabled), float(self.adapt_normalise)

    # The layer norms of the last healthy step live in the kernel's buffer; read them as a list
    # only when asked (the log's signals), not every step.
    @property
    def _norms(self) -> list[float]:
        return self._norms_arr.tolist()

    @_norms.setter
    def _norms(self, values) -> None:
        self._norms_arr[:] = values

    # Public API (NNObserver's) ---------------------------------------------------------------
    def reset(self, euler_rad: Sequence[float], rates_rad_s: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        if self._st is None:
            self._setup_buffers()
        self._wflat[:] = self._w_pretrained
        st = self._st
        st[:] = 0.0
        ang = [float(v) for v in euler_rad]
        ang[2] = _wrap_py(ang[2])
        st[S_ANG:S_ANG + 3] = ang
        st[S_W:S_W + 3] = [float(v) for v in rates_rad_s]
        st[S_YPREV:S_YPREV + 3] = ang
        st[S_THRF] = self.hover_thrust_n
        st[S_FBRATES:S_FBRATES + 3] = st[S_W:S_W + 3]
        self.healthy = True
        self.reason = ""
        self._norms = self.net.layer_norms()

    def recover(self) -> None:
        st = self._st
        ang = st[S_FBPREV:S_FBPREV + 3].tolist() if st[S_FBPREV_OK] else st[S_ANG:S_ANG + 3].tolist()
        rates = st[S_FBRATES:S_FBRATES + 3].tolist()
        keep = st[S_TAUF:S_THRF + 1].copy(), st[S_FBPREV:S_FBPREV_OK + 1].copy(), \
            st[S_GYROLP:S_GYROLP_OK + 1].copy(), self.trips, self.rejected
        self.reset(ang, rates)
        st[S_TAUF:S_THRF + 1], st[S_FBPREV:S_FBPREV_OK + 1], st[S_GYROLP:S_GYROLP_OK + 1] = keep[:3]
        self.trips, self.rejected = keep[3:]

    def update(self, dt_s: float, euler_meas_rad: Sequence[float], gyro_rad_s: Sequence[float] | None,
               torque_nm: Sequence[float], landed: bool = False, thrust_n: float | None = None) -> RateEstimate:
        y0, y1, y2 = euler_meas_rad
        t0, t1, t2 = torque_nm
        if gyro_rad_s is None:
            has_gyro, gx, gy, gz = False, 0.0, 0.0, 0.0
        else:
            has_gyro = True
            gx, gy, gz = gyro_rad_s
        tn = math.nan if thrust_n is None else thrust_n
        # the discretisation and the learning-rate vectors change only with dt (Python, cached)
        if dt_s != self._disc_dt and dt_s > 0.0 and math.isfinite(dt_s):
            self._discretise(dt_s)
            self._disc_arr[:] = self._disc
        if dt_s != self._rates_dt and dt_s > 0.0 and math.isfinite(dt_s) and self.adapt_enabled:
            self._set_rates(dt_s)
        status, layer, rej = _kernel(self._buf, self._meta, self.healthy, bool(landed),
                                     dt_s, y0, y1, y2, has_gyro, gx, gy, gz, t0, t1, t2, tn)
        if rej:
            self.rejected += 1
        if status >= TRIP_STATE:
            self._trip(self._trip_reason(status, layer))
        return self._estimate()

    def _trip_reason(self, status: int, layer: int) -> str:
        # the reference's messages (NNObserver._check_health), word for word
        info = float(self._st[S_INFO])
        if status == TRIP_STATE:
            return "non-finite observer state"
        if status == TRIP_WEIGHTS:
            return f"non-finite weights in layer {layer}"
        if status == TRIP_NORM:
            return f"layer {layer} weight norm {info:.3g} > {self.weight_norm_max:.3g}"
        if status == TRIP_TILT:
            return f"|theta_hat| {info:.3f} rad > {self.tilt_max:.3f} (Euler singularity)"
        return f"rate estimate {info:.3g} rad/s from the gyro for {int(self._st[S_DEVCOUNT])} samples"

    def signals(self) -> dict[str, float]:
        return _signals_dict(self.healthy, self.trips, self.rejected, self._st[S_G:S_ENORM + 1].tolist(),
                             self._norms_arr.tolist())

    def signals_deferred(self) -> functools.partial[dict[str, float]]:
        """:meth:`signals` of this step, made later: this step's numbers are copied now (two
        small lists), the dict is built when called. The compiled NDI-FTSMC logs through it,
        so a cycle does not build a dict the log formats only after the setpoint is sent."""
        return functools.partial(_signals_dict, self.healthy, self.trips, self.rejected,
                                 self._st[S_G:S_ENORM + 1].tolist(), self._norms_arr.tolist())

    @property
    def g_hat(self):
        g = self._st[S_G:S_G + 3].tolist()
        return (g[0], g[1], g[2])

    @property
    def fallback_rates(self):
        f = self._st[S_FBRATES:S_FBRATES + 3].tolist()
        return (f[0], f[1], f[2])

    def _estimate(self) -> RateEstimate:
        st = self._st
        if self.healthy:
            v = st[0:6].tolist()
            return _rate_estimate((v[0], v[1], v[2]), (v[3], v[4], v[5]), True, "")
        ang = st[S_FBPREV:S_FBPREV + 3].tolist() if st[S_FBPREV_OK] else st[S_ANG:S_ANG + 3].tolist()
        f = st[S_FBRATES:S_FBRATES + 3].tolist()
        return _rate_estimate((ang[0], ang[1], ang[2]), (f[0], f[1], f[2]), False, self.reason)


def _signals_dict(healthy: bool, trips: int, rejected: int, g_e: list[float], norms: list[float]) -> dict[str, float]:
    # FusedNNObserver.signals from the copied numbers (g_e: Ĝ and ‖e_y‖, slots S_G..S_ENORM)
    s = {
        "obs_healthy": 1.0 if healthy else 0.0,
        "obs_trips": float(trips),
        "obs_rejected": float(rejected),
        "obs_e_y_norm_rad": g_e[3],
        "obs_g_hat_p_rad_s2": g_e[0],
        "obs_g_hat_q_rad_s2": g_e[1],
        "obs_g_hat_r_rad_s2": g_e[2],
    }
    for i, n in enumerate(norms):
        s[f"obs_w_norm_{i}"] = n
    return s


def _rate_estimate(euler, rates, healthy: bool, reason: str) -> RateEstimate:
    """RateEstimate(euler, rates, healthy, reason), the same object: a frozen dataclass's
    __init__ sets each field through object.__setattr__ (1.3 µs, as long as the kernel's
    arithmetic); filling its __dict__ directly takes a third of that."""
    e = object.__new__(RateEstimate)
    e.__dict__.update(euler_rad=euler, rates_frd_rad_s=rates, healthy=healthy, reason=reason)
    return e


def _wrap_py(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi
