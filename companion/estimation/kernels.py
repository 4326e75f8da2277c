"""The observer's math, once: the NN Luenberger step with its network, adaptation and health
monitor (:func:`observer_step`, one vehicle), the same for N vehicles (:func:`observer_step_batch`,
row i of a 2-D buffer is vehicle i), :func:`observer_reset`, :func:`observer_recover`, and the
network's forward pass and online update (:func:`network_forward`, :func:`network_adapt`, what
``Mlp.forward``/``Mlp.adapt`` run). Plain scalar Python over float64 arrays, compiled by numba;
``companion.jit.select`` gives the same source interpreted. The owners are
:class:`~companion.estimation.observer.NNObserver` (N = 1) and
:class:`~companion.estimation.observer_batch.BatchedNNObserver`.

Layout of one vehicle's row (:func:`layout`): state | parameters | discretisation |
normalisation | layer norms | weights | activations | learning rates × dt | deltas and steps | learning
rates | pre-trained weights. Every layer's augmented matrix ``[W | b]`` is row-major in the
weights, every layer input ``[h; 1]`` in the activations. ``meta`` = [n_layers, sizes…,
offsets…] is shared by the rows: two array arguments instead of eleven, because numba's
dispatcher costs ~0.15 µs per array.

Numerics: the operations of the observer's specification (docs/observer.md) in a fixed order,
no fast-math; the matrix-vector products and the norms summed in index order.

Compilation: explicit signatures and ``cache=True`` (companion/jit.py), so each kernel is
compiled once per machine into ``__pycache__`` and loaded from there afterwards; building the
first observer in a process costs the load (~0.2 s), never a control cycle. The per-vehicle
kernel is callable from other compiled code (a fused controller + observer batch).
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from .. import jit
from .position_filter import lowpass3_step

# Slots of the state (the first slice of a row).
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
S_EST = 30         # the estimate returned: angles (3), rates (3) — the fallback's once tripped ...
S_HEALTHY = 36     # ... 1.0 while healthy (right after the estimate: one read gives both)
S_TRIPS = 37       # trips so far (reset() keeps it)
S_REJECTED = 38    # rejected inputs so far (reset() keeps it)
S_TRIP = 39        # the status of the last trip (TRIP_*), 0 while healthy
S_TRIP_LAYER = 40  # the layer a trip names, −1 if none
N_STATE = 41

# Slots of the parameters.
P_GAMMA, P_BETA, P_UPSILON, P_GMAX, P_LAG, P_HOVER, P_WNMAX, P_DEVMAX, P_DEVSAMPLES, P_TILTMAX, \
    P_FBCUT, P_FBGW, P_ADAPT, P_NORMALISE = range(14)
N_PAR = 14

# Slices of a row, in order (layout()).
(R_ST, R_PAR, R_DISC, R_NRM, R_NORMS, R_W, R_A, R_RATES, R_D, R_LR, R_W0) = range(11)

# What a step returns (status); a trip's layer and value are in S_TRIP_LAYER, S_INFO.
OK = 0              # the healthy path ran
REJECTED = 1        # dt or an angle not usable: nothing changed
UNHEALTHY = 2       # already tripped: only the fallback ran
LANDED = 3          # held at the measurement
TRIP_STATE = 10     # non-finite observer state
TRIP_WEIGHTS = 11   # non-finite weights in a layer
TRIP_NORM = 12      # a layer's norm above the bound
TRIP_TILT = 13      # |θ̂| above the bound
TRIP_GYRO = 14      # ω̂ far from the gyro for too long
TRIP_EXTERNAL = 15  # tripped by its owner (NNObserver._trip)

_TWO_PI = 2.0 * math.pi


def layout(sizes: tuple[int, ...]) -> tuple[np.ndarray, int]:
    """``meta`` (int64: n_layers, sizes, the 12 offsets of a row's slices) and a row's length."""
    n_layers = len(sizes) - 1
    n_in, n_out = sizes[0], sizes[-1]
    n_w = sum(sizes[i + 1] * (sizes[i] + 1) for i in range(n_layers))
    n_a = sum(n + 1 for n in sizes[:-1])
    dmax = max(max(sizes[1:]), max(sizes[:-1]) + 1)
    lengths = (N_STATE, N_PAR, 12, 2 * n_in + 2 * n_out, n_layers, n_w, n_a, n_a, 3 * dmax, n_a, n_w)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    meta = np.concatenate([[n_layers], sizes, offsets]).astype(np.int64)
    return meta, int(offsets[-1])


def trip_reason(status: int, layer: int, info: float, dev_count: float, weight_norm_max: float,
                tilt_max: float) -> str:
    """The health monitor's message for a trip ``status`` (TRIP_*)."""
    if status == TRIP_STATE:
        return "non-finite observer state"
    if status == TRIP_WEIGHTS:
        return f"non-finite weights in layer {layer}"
    if status == TRIP_NORM:
        return f"layer {layer} weight norm {info:.3g} > {weight_norm_max:.3g}"
    if status == TRIP_TILT:
        return f"|theta_hat| {info:.3f} rad > {tilt_max:.3f} (Euler singularity)"
    return f"rate estimate {info:.3g} rad/s from the gyro for {int(dev_count)} samples"


# ---------------------------------------------------------------------------------- helpers
def _wrap(a):
    # companion.frames.wrap_pi, the same operations ((a + π) mod 2π − π, Python's modulo)
    return (a + math.pi) % _TWO_PI - math.pi


def _clip_py(v, gm):
    # min(gm, max(−gm, v)) with Python's semantics, NaN included (max(−gm, nan) is −gm)
    lo = v if v > -gm else -gm   # noqa: FURB136 - not max(): numba's max(−gm, nan) is nan
    return lo if lo < gm else gm  # noqa: FURB136


def _forward(wflat, aflat, lay, y):
    """The network's forward pass from its normalised input (already in aflat[0:n_in]): sigmoid
    hidden layers into the activations, the linear output layer's raw output into y. Four
    output rows at a time, then two, then one (independent sums, each in index order: the same
    numbers as one row at a time, without waiting on one addition chain)."""
    n_layers = lay.size - 1
    wo = 0
    ao = 0
    for li in range(n_layers):
        fan_in = lay[li] + 1
        fan_out = lay[li + 1]
        an = ao + fan_in
        hidden = li < n_layers - 1
        r = 0
        while r < fan_out:
            left = fan_out - r
            k = 4 if left >= 4 else (2 if left >= 2 else 1)
            row = wo + r * fan_in
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            acc3 = 0.0
            if k == 4:
                for c in range(fan_in):
                    x = aflat[ao + c]
                    acc0 += wflat[row + c] * x
                    acc1 += wflat[row + fan_in + c] * x
                    acc2 += wflat[row + 2 * fan_in + c] * x
                    acc3 += wflat[row + 3 * fan_in + c] * x
            elif k == 2:
                for c in range(fan_in):
                    x = aflat[ao + c]
                    acc0 += wflat[row + c] * x
                    acc1 += wflat[row + fan_in + c] * x
            else:
                for c in range(fan_in):
                    acc0 += wflat[row + c] * aflat[ao + c]
            for j in range(k):
                acc = acc0 if j == 0 else (acc1 if j == 1 else (acc2 if j == 2 else acc3))
                if hidden:
                    aflat[an + r + j] = 1.0 / (math.exp(-acc) + 1.0)
                else:
                    y[r + j] = acc
            r += k
        wo += fan_out * fan_in
        ao = an


def _adapt(wflat, aflat, rflat, dflat, lay, decay, normalise):
    """The modified back-propagation with e-modification, for the input of the last forward
    pass: dflat[0:n_out] holds the output layer's δ (in the raw output's units);
    δ_{i−1} = (W_iᵀ δ_i) ⊙ h(1 − h) with this step's weights, then every layer
    Ŵ ← decay·Ŵ + δ (a ⊙ rates)ᵀ, the step divided by 1 + ‖a‖² if ``normalise``. dflat holds δ
    of the layer being updated at [0, fan_out), δ of the layer below at [dmax, dmax + fan_in − 1)
    and the layer's step a ⊙ rates at [2 dmax, 2 dmax + fan_in). The sums of δ_{i−1}, four
    at a time, each in index order."""
    n_layers = lay.size - 1
    dmax = dflat.size // 3
    hso = 2 * dmax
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
            c = 0
            while c < fan_in - 1:
                k = min(4, fan_in - 1 - c)
                acc0 = 0.0
                acc1 = 0.0
                acc2 = 0.0
                acc3 = 0.0
                if k == 4:
                    for r in range(fan_out):
                        dr = dflat[r]
                        base = wo + r * fan_in + c
                        acc0 += wflat[base] * dr
                        acc1 += wflat[base + 1] * dr
                        acc2 += wflat[base + 2] * dr
                        acc3 += wflat[base + 3] * dr
                else:
                    for r in range(fan_out):
                        acc0 += wflat[wo + r * fan_in + c] * dflat[r]
                for j in range(k):
                    acc = acc0 if j == 0 else (acc1 if j == 1 else (acc2 if j == 2 else acc3))
                    h = aflat[ao + c + j]
                    dflat[dmax + c + j] = acc * ((1.0 - h) * h)
                c += 1 if k < 4 else 4
        scale = 1.0
        if normalise:
            ss = 0.0
            for c in range(fan_in):
                ss += aflat[ao + c] * aflat[ao + c]
            scale = 1.0 / (1.0 + ss)
        for c in range(fan_in):
            hs = aflat[ao + c] * rflat[ao + c]
            if normalise:
                hs *= scale
            dflat[hso + c] = hs
        r = 0
        while r < fan_out:
            row = wo + r * fan_in
            if r + 1 < fan_out:
                # two rows per pass over the step (each element's operations as one row at a time)
                dr = dflat[r]
                dr1 = dflat[r + 1]
                row1 = row + fan_in
                if decay != 1.0:
                    for c in range(fan_in):
                        hs = dflat[hso + c]
                        wflat[row + c] = wflat[row + c] * decay + dr * hs
                        wflat[row1 + c] = wflat[row1 + c] * decay + dr1 * hs
                else:
                    for c in range(fan_in):
                        hs = dflat[hso + c]
                        wflat[row + c] = wflat[row + c] + dr * hs
                        wflat[row1 + c] = wflat[row1 + c] + dr1 * hs
                r += 2
            else:
                dr = dflat[r]
                if decay != 1.0:
                    for c in range(fan_in):
                        wflat[row + c] = wflat[row + c] * decay + dr * dflat[hso + c]
                else:
                    for c in range(fan_in):
                        wflat[row + c] = wflat[row + c] + dr * dflat[hso + c]
                r += 1
        if li > 0:
            for c in range(fan_in - 1):
                dflat[c] = dflat[dmax + c]
            wo -= lay[li] * (lay[li - 1] + 1)
            ao -= lay[li - 1] + 1


def _layer_norms(wflat, lay, norms):
    """The Frobenius norm of each layer's [W | b]; four layers at a time (independent sums,
    each in index order: the same numbers as one layer at a time, without waiting on one
    addition chain)."""
    n_layers = lay.size - 1
    wo = 0
    li = 0
    while li < n_layers:
        k = min(4, n_layers - li)
        n0 = lay[li + 1] * (lay[li] + 1)
        n1 = lay[li + 2] * (lay[li + 1] + 1) if k > 1 else 0
        n2 = lay[li + 3] * (lay[li + 2] + 1) if k > 2 else 0
        n3 = lay[li + 4] * (lay[li + 3] + 1) if k > 3 else 0
        o1 = wo + n0
        o2 = o1 + n1
        o3 = o2 + n2
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        m = min(min(n0, n1), min(n2, n3))      # every sum runs together up to the shortest
        for j in range(m):
            x0 = wflat[wo + j]
            x1 = wflat[o1 + j]
            x2 = wflat[o2 + j]
            x3 = wflat[o3 + j]
            s0 += x0 * x0
            s1 += x1 * x1
            s2 += x2 * x2
            s3 += x3 * x3
        for j in range(m, n0):
            s0 += wflat[wo + j] * wflat[wo + j]
        for j in range(m, n1):
            s1 += wflat[o1 + j] * wflat[o1 + j]
        for j in range(m, n2):
            s2 += wflat[o2 + j] * wflat[o2 + j]
        for j in range(m, n3):
            s3 += wflat[o3 + j] * wflat[o3 + j]
        for j in range(k):
            norms[li + j] = math.sqrt(s0 if j == 0 else (s1 if j == 1 else (s2 if j == 2 else s3)))
        wo = o3 + n3
        li += k


def _write_estimate(st):
    """The estimate into S_EST: the observer's while healthy, else the fallback's (the measured
    angles it last saw, or the observer's last angles if it saw none, and its rates)."""
    if st[S_HEALTHY] != 0.0:
        for j in range(6):
            st[S_EST + j] = st[S_ANG + j]
    else:
        src = S_FBPREV if st[S_FBPREV_OK] != 0.0 else S_ANG
        for j in range(3):
            st[S_EST + j] = st[src + j]
            st[S_EST + 3 + j] = st[S_FBRATES + j]


# ------------------------------------------------------------------------------ the step
def _step(buf, meta, healthy, landed, dt, y0, y1, y2, has_gyro, gx, gy, gz, t0, t1, t2, tn):
    """One observer step on a vehicle's row; returns (status, layer, rejected increment)."""
    nl = meta[0]
    lay = meta[1:nl + 2]
    o = meta[nl + 2:]
    st = buf[o[R_ST]:o[R_ST + 1]]
    par = buf[o[R_PAR]:o[R_PAR + 1]]
    disc = buf[o[R_DISC]:o[R_DISC + 1]]
    nrm = buf[o[R_NRM]:o[R_NRM + 1]]
    norms = buf[o[R_NORMS]:o[R_NORMS + 1]]
    wflat = buf[o[R_W]:o[R_W + 1]]
    aflat = buf[o[R_A]:o[R_A + 1]]
    rflat = buf[o[R_RATES]:o[R_RATES + 1]]
    dflat = buf[o[R_D]:o[R_D + 1]]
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

    # Applied torque through the actuators' lag: what acts on the body, not what was asked.
    # The network sees the value at mid-step, so Ĝ stands for the step's mean.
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

    # Fallback: the measured angles' rates through R_W⁻¹, blended with the gyro, low-passed.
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
        lowpass3_step(st, S_GYROLP, S_GYROLP_OK, k, gx, gy, gz)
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
        # the free-body model does not hold on the ground (it takes the torque): held at the
        # measurement, rates from the fallback, no Ĝ, no adaptation, no model-based checks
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

    # Network input (observer.INPUT_NAMES: measured roll/pitch and estimated rates at the step's
    # start, the applied torque and thrust), normalised: nrm = [in_mean | 1/in_scale | out_mean |
    # out_scale]; the forward pass; Ĝ clipped to ±g_max.
    n_layers = lay.size - 1
    n_in = lay[0]
    n_out = lay[n_layers]
    x = (st[S_YPREV], st[S_YPREV + 1], st[S_W], st[S_W + 1], st[S_W + 2], m0, m1, m2,
         t0 - m0, t1 - m1, t2 - m2, mt, tn - mt)
    for j in range(n_in):
        aflat[j] = (x[j] - nrm[j]) * nrm[n_in + j]
    _forward(wflat, aflat, lay, dflat)      # the raw output y_net into dflat, for the moment
    gm = par[P_GMAX]
    on = 2 * n_in
    g0 = _clip_py(dflat[0] * nrm[on + n_out] + nrm[on], gm)
    g1 = _clip_py(dflat[1] * nrm[on + n_out + 1] + nrm[on + 1], gm)
    g2 = _clip_py(dflat[2] * nrm[on + n_out + 2] + nrm[on + 2], gm)

    # Exact step of the linear part from the previous sample to this one (observer.discretise):
    # the measured angle first-order held, Ĝ and the kinematic coupling R_W ω̂ − ω̂ zero-order
    # held. Angles relative to Θ̂ so that ψ wraps once.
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
    # the output error at this sample (a posteriori), the e_y of the adaptation law
    e0 = y0 - st[S_ANG]
    e1 = y1 - st[S_ANG + 1]
    e2 = _wrap(y2 - st[S_ANG + 2])
    e_norm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    st[S_ENORM] = e_norm

    if par[P_ADAPT] != 0.0:
        # δ_L = −(C H⁻¹ B)ᵀ e_y = e_y/β (observer.output_sensitivity), ⊙ out_scale into y_net's units
        inv_b = -(-1.0 / bet)
        decay = math.exp(-dt * par[P_UPSILON] * e_norm)
        dflat[0] = e0 * inv_b * nrm[on + n_out]
        dflat[1] = e1 * inv_b * nrm[on + n_out + 1]
        dflat[2] = e2 * inv_b * nrm[on + n_out + 2]
        _adapt(wflat, aflat, rflat, dflat, lay, decay, par[P_NORMALISE] != 0.0)

    # Health: finite state, finite and bounded weights, |θ̂| below the Euler singularity, ω̂
    # near the low-passed gyro (a sustained deviation only).
    for j in range(6):
        if not math.isfinite(st[j]):
            return TRIP_STATE, -1, rej
    if not (math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2)):
        return TRIP_STATE, -1, rej
    _layer_norms(wflat, lay, norms)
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


def observer_step(buf, meta, landed, dt, y0, y1, y2, has_gyro, gx, gy, gz, t0, t1, t2, tn):
    """One observer step of one vehicle (its row ``buf``): ``dt`` [s], the measured angles now
    [rad], the gyro [rad/s] (``has_gyro`` False: none), the torque [N m] and collective thrust [N]
    applied over the last step (a non-finite thrust: the hover thrust). Counts rejected inputs
    and trips, writes the estimate into S_EST; returns the status (OK, REJECTED, ..., TRIP_*).
    A non-finite dt or angle is rejected (nothing changes), a non-finite torque is zeroed and
    counted, a non-finite gyro treated as absent: it never fails on bad numbers."""
    o = meta[meta[0] + 2:]
    st = buf[o[R_ST]:o[R_ST + 1]]
    status, layer, rej = _step(buf, meta, st[S_HEALTHY] != 0.0, landed, dt, y0, y1, y2, has_gyro,
                               gx, gy, gz, t0, t1, t2, tn)
    if rej:
        st[S_REJECTED] += 1.0
    if status >= TRIP_STATE:
        st[S_HEALTHY] = 0.0
        st[S_TRIPS] += 1.0
        st[S_TRIP] = status
        st[S_TRIP_LAYER] = layer
    _write_estimate(st)
    return status


def observer_step_batch(bufs, meta, landed, dt, euler, gyro, torque, thrust, status, est):
    """:func:`observer_step` for every row i of ``bufs`` (N, row length): angles, gyro, torque
    (3, N), thrust (N,) [N] (NaN: the hover thrust), landed (N,); a non-finite gyro is treated
    as absent. The status into ``status`` (N,), the estimates (angles, rates) into ``est`` (6, N)."""
    o = meta[meta[0] + 2:]
    s0 = o[R_ST]
    for i in prange(bufs.shape[0]):     # the rows are independent (jit.parallel runs them on threads)
        row = bufs[i]
        status[i] = observer_step(row, meta, landed[i], dt, euler[0, i], euler[1, i], euler[2, i], True,
                                  gyro[0, i], gyro[1, i], gyro[2, i], torque[0, i], torque[1, i], torque[2, i],
                                  thrust[i])
        for j in range(6):
            est[j, i] = row[s0 + S_EST + j]


def observer_reset(buf, meta, phi, theta, psi, p, q, r):
    """Start from these angles [rad] and body rates [rad/s] with the pre-trained network;
    healthy; the counters of trips and rejected inputs kept."""
    nl = meta[0]
    lay = meta[1:nl + 2]
    o = meta[nl + 2:]
    st = buf[o[R_ST]:o[R_ST + 1]]
    par = buf[o[R_PAR]:o[R_PAR + 1]]
    wflat = buf[o[R_W]:o[R_W + 1]]
    w0 = buf[o[R_W0]:o[R_W0 + 1]]
    for j in range(wflat.size):
        wflat[j] = w0[j]
    trips = st[S_TRIPS]
    rejected = st[S_REJECTED]
    for j in range(st.size):
        st[j] = 0.0
    st[S_TRIPS] = trips
    st[S_REJECTED] = rejected
    psi = _wrap(psi)
    st[S_ANG] = phi
    st[S_ANG + 1] = theta
    st[S_ANG + 2] = psi
    st[S_W] = p
    st[S_W + 1] = q
    st[S_W + 2] = r
    st[S_YPREV] = phi
    st[S_YPREV + 1] = theta
    st[S_YPREV + 2] = psi
    st[S_THRF] = par[P_HOVER]
    st[S_FBRATES] = p
    st[S_FBRATES + 1] = q
    st[S_FBRATES + 2] = r
    st[S_HEALTHY] = 1.0
    st[S_TRIP_LAYER] = -1.0
    _layer_norms(wflat, lay, buf[o[R_NORMS]:o[R_NORMS + 1]])
    _write_estimate(st)


def observer_recover(buf, meta):
    """The explicit recovery after a trip: the network back to its pre-trained weights, the
    observer's state from the fallback estimate; healthy again. The actuator lag's, the
    fallback's and the gyro filter's state and the counters are kept."""
    o = meta[meta[0] + 2:]
    st = buf[o[R_ST]:o[R_ST + 1]]
    src = S_FBPREV if st[S_FBPREV_OK] != 0.0 else S_ANG
    a0, a1, a2 = st[src], st[src + 1], st[src + 2]
    r0, r1, r2 = st[S_FBRATES], st[S_FBRATES + 1], st[S_FBRATES + 2]
    keep = np.empty(12)
    for j in range(4):
        keep[j] = st[S_TAUF + j]            # torque (3) and thrust through the lag
        keep[4 + j] = st[S_FBPREV + j]      # the fallback's angles and their flag
        keep[8 + j] = st[S_GYROLP + j]      # the low-passed gyro and its flag
    observer_reset(buf, meta, a0, a1, a2, r0, r1, r2)
    for j in range(4):
        st[S_TAUF + j] = keep[j]
        st[S_FBPREV + j] = keep[4 + j]
        st[S_GYROLP + j] = keep[8 + j]
    _write_estimate(st)


# -------------------------------------------------------------------- the network alone (Mlp)
def network_forward(wflat, aflat, lay, nrm, x, g):
    """``Mlp.forward``: the physical output g for the physical input x (nrm = [in_mean |
    1/in_scale | out_mean | out_scale]), the activations left in aflat."""
    n_in = lay[0]
    n_out = lay[lay.size - 1]
    for j in range(n_in):
        aflat[j] = (x[j] - nrm[j]) * nrm[n_in + j]
    _forward(wflat, aflat, lay, g)
    on = 2 * n_in
    for j in range(n_out):
        g[j] = g[j] * nrm[on + n_out + j] + nrm[on + j]


def network_adapt(wflat, aflat, rflat, dflat, lay, nrm, delta_out, decay, normalise):
    """``Mlp.adapt``: one step of the observer's weight update for the input of the last
    forward pass, ``delta_out`` the output signal in physical units (the negative gradient of
    the cost with respect to the output)."""
    n_in = lay[0]
    n_out = lay[lay.size - 1]
    on = 2 * n_in
    for j in range(n_out):
        dflat[j] = delta_out[j] * nrm[on + n_out + j]
    _adapt(wflat, aflat, rflat, dflat, lay, decay, normalise)


_A1 = "float64[::1]"
_I1 = "int64[::1]"
_STEP_ARGS = "float64, float64, float64, float64, boolean, float64, float64, float64, float64, float64, float64, float64"
_wrap = jit.njit_cached("float64(float64)", inline="always")(_wrap)
_clip_py = jit.njit_cached("float64(float64, float64)", inline="always")(_clip_py)
_forward = jit.njit_cached(f"void({_A1}, {_A1}, {_I1}, {_A1})")(_forward)
_adapt = jit.njit_cached(f"void({_A1}, {_A1}, {_A1}, {_A1}, {_I1}, float64, boolean)")(_adapt)
_layer_norms = jit.njit_cached(f"void({_A1}, {_I1}, {_A1})")(_layer_norms)
_write_estimate = jit.njit_cached(f"void({_A1})")(_write_estimate)
_step = jit.njit_cached(f"Tuple((int64, int64, int64))({_A1}, {_I1}, boolean, boolean, {_STEP_ARGS})")(_step)
observer_step = jit.njit_cached(f"int64({_A1}, {_I1}, boolean, {_STEP_ARGS})")(observer_step)
observer_step_batch = jit.njit_cached(
    f"void(float64[:, ::1], {_I1}, boolean[::1], float64, float64[:, ::1], float64[:, ::1], float64[:, ::1], "
    f"{_A1}, int64[::1], float64[:, ::1])")(observer_step_batch)
observer_reset = jit.njit_cached(f"void({_A1}, {_I1}, float64, float64, float64, float64, float64, float64)")(
    observer_reset)
observer_recover = jit.njit_cached(f"void({_A1}, {_I1})")(observer_recover)
network_forward = jit.njit_cached(f"void({_A1}, {_A1}, {_I1}, {_A1}, {_A1}, {_A1})")(network_forward)
network_adapt = jit.njit_cached(f"void({_A1}, {_A1}, {_A1}, {_A1}, {_I1}, {_A1}, {_A1}, float64, boolean)")(
    network_adapt)
