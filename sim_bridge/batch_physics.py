"""The batched simulator's physics between two control instants in one compiled call: for each
vehicle, its ``steps`` physics steps in its wind (the gust filters advanced where the shared clock
says, at the vehicle's height and airspeed), as

    for _ in range(steps):
        plant.step(wind.sample(plant.t_s, plant.x))

does it, to the bit: the same per-vehicle kernels (sim_bridge.dynamics.plant_step_row,
sim_bridge.wind.gust_update_row) in the same order for each vehicle. Vehicles are independent,
so running one vehicle's steps together (its numbers stay in the cache) changes no number, and
neither does spreading the vehicles over threads (``parallel``: numba's ``prange``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from companion import jit

from .dynamics import F_STATUS, IN_WIND, STATUS_OK, X, BatchedQuadrotor, plant_step_row
from .wind import OUT_WIND, BatchedWind, gust_update_row


@jit.njit_cached()
def physics_steps(S, F, P, IN, G, WP, HV, nbuf, nidx, OUT, gust_dt, steps0, dt_s, diverged_at_s):
    """``gust_dt.size`` physics steps of every vehicle (plant_step's arrays S, F, P, IN; the
    wind's G, WP, HV, normals, OUT): before step s, where ``gust_dt[s]`` ≥ 0, the gust update over
    that interval at the vehicle's height and airspeed against the wind it last had (as
    BatchedWind.sample); then the step in the wind. A vehicle that leaves the model in step s
    gets ``diverged_at_s`` = (steps0 + s + 1)·dt_s (BatchedQuadrotor.step's clock)."""
    for i in prange(S.shape[0]):
        for s in range(gust_dt.size):
            g = gust_dt[s]
            if g >= 0.0:
                HV[0, i] = -S[i, X + 2]
                a0 = S[i, X + 3] - OUT[OUT_WIND, i]
                a1 = S[i, X + 4] - OUT[OUT_WIND + 1, i]
                a2 = S[i, X + 5] - OUT[OUT_WIND + 2, i]
                HV[1, i] = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
                gust_update_row(G, WP, g, HV, nbuf, nidx, OUT, i)
            IN[i, IN_WIND] = OUT[OUT_WIND, i]
            IN[i, IN_WIND + 1] = OUT[OUT_WIND + 1, i]
            IN[i, IN_WIND + 2] = OUT[OUT_WIND + 2, i]
            if plant_step_row(S, F, P, IN, i):
                diverged_at_s[i] = (steps0 + s + 1) * dt_s
                F[i, F_STATUS] = STATUS_OK


def advance(plant: BatchedQuadrotor, wind: BatchedWind, steps: int, parallel: bool = False,
            backend: str | None = None) -> None:
    """``steps`` physics steps of the batch in its wind (see the module docstring); ``parallel``:
    the vehicles spread over numba's threads; ``backend``: companion.jit's."""
    if steps <= 0:
        return
    k0 = plant.steps
    times = [plant.t_s] + [(k0 + s) * plant.dt_s for s in range(1, steps)]
    gust_dt = wind.schedule(times)
    if parallel and jit.resolve_backend(backend) == "compiled":
        kernel = jit.parallel(physics_steps)
    else:
        kernel = jit.select(physics_steps, backend)
    noise = wind._noise
    kernel(plant._S, plant._F, plant._P, plant._IN, wind._G, wind._WP, wind._HV, noise.buf, noise.idx, wind._OUT,
           gust_dt, k0, plant.dt_s, plant.diverged_at_s)
    plant.steps = k0 + steps
    plant.t_s = plant.steps * plant.dt_s
