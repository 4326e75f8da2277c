"""The batched plant's physics step as one compiled loop over the vehicles (numba).

Optional accelerator of :class:`sim_bridge.batch.BatchedQuadrotor` (``backend="numba"``,
the default when numba is installed: a core dependency). Why: the numpy form spends
its time in ~400 array operations per step (call overhead and memory traffic, each value
written and read again), and half of the rest in sin/cos; here each vehicle's step stays in
registers, one pass over the batch.

The loop body is ``Quadrotor.advance_step`` / ``Quadrotor._rk4_inline`` for one vehicle, the
same floating-point operations in the same order (the external force and torque are the
zeros the simulation passes), with libm's sin/cos as the scalar plant's ``math`` module: no
fast-math, so no reassociation and no fused multiply-add, and the result is the scalar
plant's to the bit (tests/test_batched_sim.py checks it to 1e-12 and reports any
difference).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@numba.njit(cache=True, inline="always")
def _rotor_terms(w0, w1, w2, w3, c0, c1, c2, c3, alloc, i, spin, ir, k_react):
    """(T, τx, τy, τz − ḣ, h) of vehicle i: Quadrotor._wrench and _rotor_terms."""
    s1, s2, s3, s4 = w0 * w0, w1 * w1, w2 * w2, w3 * w3
    thrust = alloc[0, 0, i] * s1 + alloc[0, 1, i] * s2 + alloc[0, 2, i] * s3 + alloc[0, 3, i] * s4
    tx = alloc[1, 0, i] * s1 + alloc[1, 1, i] * s2 + alloc[1, 2, i] * s3 + alloc[1, 3, i] * s4
    ty = alloc[2, 0, i] * s1 + alloc[2, 1, i] * s2 + alloc[2, 2, i] * s3 + alloc[2, 3, i] * s4
    tz = alloc[3, 0, i] * s1 + alloc[3, 1, i] * s2 + alloc[3, 2, i] * s3 + alloc[3, 3, i] * s4
    h = ir * (spin[0] * w0 + spin[1] * w1 + spin[2] * w2 + spin[3] * w3)
    if k_react > 0.0:
        tz -= k_react * (spin[0] * (c0 - w0) + spin[1] * (c1 - w1) + spin[2] * (c2 - w2) + spin[3] * (c3 - w3))
    return thrust, tx, ty, tz, h


@numba.njit(cache=True)
def step_batch(x, omega, omega_cmd, on_ground, alive, ground, wind, alloc, spin, ir, k_react, lag, e_half, e_full,
               inv_m, mass, g, c1, c2, inertia, cr, dt, fric, level, theta_limit, newly_bad):
    """One physics step of every live vehicle, in place: ``x`` (12, N), ``omega`` (4, N),
    ``on_ground`` (N,); a vehicle that goes non-finite or past the pitch limit is left at its
    last state, ``alive`` cleared and ``newly_bad`` set (the scalar plant raises there)."""
    n = x.shape[1]
    hh = 0.5 * dt
    s6 = dt / 6.0
    fen = fee = fed = 0.0
    mex = mey = mez = 0.0
    for i in range(n):
        if not alive[i]:
            continue
        cw0, cw1, cw2, cw3 = omega_cmd[0, i], omega_cmd[1, i], omega_cmd[2, i], omega_cmd[3, i]
        if lag[i]:
            a0, a1, a2, a3 = omega[0, i], omega[1, i], omega[2, i], omega[3, i]
            eh, ef = e_half[i], e_full[i]
            h0, h1, h2, h3 = cw0 + (a0 - cw0) * eh, cw1 + (a1 - cw1) * eh, cw2 + (a2 - cw2) * eh, cw3 + (a3 - cw3) * eh
            f0, f1, f2, f3 = cw0 + (a0 - cw0) * ef, cw1 + (a1 - cw1) * ef, cw2 + (a2 - cw2) * ef, cw3 + (a3 - cw3) * ef
        else:
            a0, a1, a2, a3 = cw0, cw1, cw2, cw3
            h0, h1, h2, h3 = cw0, cw1, cw2, cw3
            f0, f1, f2, f3 = cw0, cw1, cw2, cw3
        kr = k_react[i]
        irr = ir[i]
        rt0 = _rotor_terms(a0, a1, a2, a3, cw0, cw1, cw2, cw3, alloc, i, spin, irr, kr)
        wn, we, wd = wind[0, i], wind[1, i], wind[2, i]
        n0, e0, d0 = x[0, i], x[1, i], x[2, i]
        vn0, ve0, vd0 = x[3, i], x[4, i], x[5, i]
        ph0, th0, ps0 = x[6, i], x[7, i], x[8, i]
        p0, q0, r0 = x[9, i], x[10, i], x[11, i]
        im, gi = inv_m[i], g[i]
        c1x, c1y, c1z = c1[0, i], c1[1, i], c1[2, i]
        c2x, c2y, c2z = c2[0, i], c2[1, i], c2[2, i]
        ix, iy, iz = inertia[0, i], inertia[1, i], inertia[2, i]
        crx, cry, crz = cr[0, i], cr[1, i], cr[2, i]
        hold = False
        if on_ground[i]:
            # Quadrotor._lifts_off: does the net vertical force point up?
            ad = vd0 - wd
            fd = -rt0[0] * math.cos(ph0) * math.cos(th0) - (c1z + c2z * abs(ad)) * ad + fed
            hold = not (gi * mass[i] + fd < 0.0)
        if hold:
            # Quadrotor._ground_hold
            nn, ee, dd = n0 + vn0 * dt, e0 + ve0 * dt, 0.0
            vn, ve, vd = vn0 * fric, ve0 * fric, 0.0
            phi, th, psi = ph0 * level, th0 * level, ps0
            p, q, r = p0 * fric, q0 * fric, r0 * fric
        else:
            rth = _rotor_terms(h0, h1, h2, h3, cw0, cw1, cw2, cw3, alloc, i, spin, irr, kr)
            rt1 = _rotor_terms(f0, f1, f2, f3, cw0, cw1, cw2, cw3, alloc, i, spin, irr, kr)
            # Quadrotor._rk4_inline, stage by stage
            nn, ee, dd, vn, ve, vd, phi, th, psi, p, q, r = n0, e0, d0, vn0, ve0, vd0, ph0, th0, ps0, p0, q0, r0
            b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = b10 = b11 = 0.0
            m0 = m1 = m2 = m3 = m4 = m5 = m6 = m7 = m8 = m9 = m10 = m11 = 0.0
            for stage in range(4):
                if stage == 0:
                    thrust, tx, ty, tz, h = rt0
                elif stage < 3:
                    thrust, tx, ty, tz, h = rth
                else:
                    thrust, tx, ty, tz, h = rt1
                sf, cf = math.sin(phi), math.cos(phi)
                st, ct = math.sin(th), math.cos(th)
                sp, cp = math.sin(psi), math.cos(psi)
                r02 = cf * st * cp + sf * sp
                r12 = cf * st * sp - sf * cp
                r22 = cf * ct
                an, ae, ad = vn - wn, ve - we, vd - wd
                dvn = (-thrust * r02 - (c1x + c2x * abs(an)) * an + fen) * im
                dve = (-thrust * r12 - (c1y + c2y * abs(ae)) * ae + fee) * im
                dvd = gi + (-thrust * r22 - (c1z + c2z * abs(ad)) * ad + fed) * im
                qs = q * sf + r * cf
                dp = ((iy - iz) * q * r - q * h + tx - crx * p + mex) / ix
                dq = ((iz - ix) * r * p + p * h + ty - cry * q + mey) / iy
                dr = ((ix - iy) * p * q + tz - crz * r + mez) / iz
                k0, k1, k2, k3, k4, k5 = vn, ve, vd, dvn, dve, dvd
                k6, k7, k8, k9, k10, k11 = p + st / ct * qs, q * cf - r * sf, qs / ct, dp, dq, dr
                # the weights of k1..k4 in k1 + 2(k2 + k3) + k4, summed in the scalar's order
                if stage == 0:
                    b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11 = k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11
                elif stage == 1:
                    m0, m1, m2, m3, m4, m5, m6, m7, m8, m9, m10, m11 = k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11
                elif stage == 2:
                    m0, m1, m2, m3, m4, m5 = m0 + k0, m1 + k1, m2 + k2, m3 + k3, m4 + k4, m5 + k5
                    m6, m7, m8, m9, m10, m11 = m6 + k6, m7 + k7, m8 + k8, m9 + k9, m10 + k10, m11 + k11
                else:
                    nn = n0 + s6 * (b0 + 2.0 * m0 + k0)
                    ee = e0 + s6 * (b1 + 2.0 * m1 + k1)
                    dd = d0 + s6 * (b2 + 2.0 * m2 + k2)
                    vn = vn0 + s6 * (b3 + 2.0 * m3 + k3)
                    ve = ve0 + s6 * (b4 + 2.0 * m4 + k4)
                    vd = vd0 + s6 * (b5 + 2.0 * m5 + k5)
                    phi = ph0 + s6 * (b6 + 2.0 * m6 + k6)
                    th = th0 + s6 * (b7 + 2.0 * m7 + k7)
                    psi = ps0 + s6 * (b8 + 2.0 * m8 + k8)
                    p = p0 + s6 * (b9 + 2.0 * m9 + k9)
                    q = q0 + s6 * (b10 + 2.0 * m10 + k10)
                    r = r0 + s6 * (b11 + 2.0 * m11 + k11)
                    break
                hs = hh if stage < 2 else dt
                nn, ee, dd = n0 + hs * k0, e0 + hs * k1, d0 + hs * k2
                vn, ve, vd = vn0 + hs * k3, ve0 + hs * k4, vd0 + hs * k5
                phi, th, psi = ph0 + hs * k6, th0 + hs * k7, ps0 + hs * k8
                p, q, r = p0 + hs * k9, q0 + hs * k10, r0 + hs * k11
            on_ground[i] = False
            if dd >= 0.0 and ground[i]:
                # touchdown: inelastic, the legs take the vertical speed; no bounce
                dd = 0.0
                vd = min(vd, 0.0)
                on_ground[i] = True
        if not (-_PI <= psi < _PI):
            psi = (psi + _PI) % _TWO_PI - _PI
        total = nn + ee + dd + vn + ve + vd + phi + th + psi + p + q + r
        if not math.isfinite(total) or abs(th) > theta_limit:
            alive[i] = False
            newly_bad[i] = True
            continue
        x[0, i], x[1, i], x[2, i], x[3, i], x[4, i], x[5, i] = nn, ee, dd, vn, ve, vd
        x[6, i], x[7, i], x[8, i], x[9, i], x[10, i], x[11, i] = phi, th, psi, p, q, r
        if lag[i]:
            omega[0, i], omega[1, i], omega[2, i], omega[3, i] = f0, f1, f2, f3
        else:
            omega[0, i], omega[1, i], omega[2, i], omega[3, i] = cw0, cw1, cw2, cw3


def warm_up() -> None:
    """Compile (or load from numba's cache) before a timed run."""
    n = 1
    x = np.zeros((12, n))
    x[2] = -1.0
    step_batch(x, np.zeros((4, n)), np.zeros((4, n)), np.zeros(n, dtype=np.bool_), np.ones(n, dtype=np.bool_),
               np.ones(n, dtype=np.bool_), np.zeros((3, n)), np.zeros((4, 4, n)), np.ones(4), np.zeros(n), np.zeros(n),
               np.ones(n, dtype=np.bool_), np.zeros(n), np.zeros(n), np.ones(n), np.ones(n), np.ones(n),
               np.zeros((3, n)), np.zeros((3, n)), np.ones((3, n)), np.zeros((3, n)), 0.001, 1.0, 1.0, 1.5,
               np.zeros(n, dtype=np.bool_))
