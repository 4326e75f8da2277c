"""The documented step claims of tests/test_ndi_ftsmc.py (test_step_settles_within_documented_time,
test_sliding_variables_reach_the_boundary_layer_in_finite_time_and_stay) for any gains file,
without replacing configs/gains/default.yaml: the same flight (`step`, 17 s, gyro rates, no
take-off phase) and the same bounds, printed rather than asserted.

    .venv/bin/python benchmarks/step_claims.py configs/gains/default.yaml out/tune/default/gains.yaml
"""

from __future__ import annotations

import sys

import numpy as np

from companion.control.gains import load_gains
from companion.control.ndi_ftsmc import NdiFtsmc
from companion.vehicle import load_vehicle
from sim_bridge.runner import run_closed_loop
from sim_bridge.scenario import load_scenario

SETTLING_BOUND_S = 4.0      # as tests/test_ndi_ftsmc.py
OVERSHOOT_BOUND_M = 0.10


def main(paths: list[str]) -> int:
    vehicle = load_vehicle("f450")
    for path in paths:
        g = load_gains(path)
        log = run_closed_loop(load_scenario("step").with_duration(17.0), NdiFtsmc(vehicle, g), vehicle)
        t, north = log.t, log.pos[:, 0]
        after = t >= 10.0                       # the 1 m north step
        outside = np.where(after & (np.abs(north - 1.0) > 0.05))[0]
        settling = t[outside[-1]] - 10.0 if len(outside) else 0.0
        s_x = log.signals["s_x"]
        inside = np.abs(s_x) <= g.position.boundary_layer[0]
        first = int(np.argmax(after & inside))
        attitude_in = all((np.abs(log.signals[n][t >= 12.0]) <= g.attitude.boundary_layer[k]).all()
                          for n, k in (("s_phi", 0), ("s_theta", 1), ("s_psi", 2)))
        print(f"{path}: settling {settling:.2f} s (< {SETTLING_BOUND_S}), overshoot "
              f"{north[after].max() - 1.0:.3f} m (< {OVERSHOOT_BOUND_M}), error after 15 s "
              f"{np.abs(north[t >= 15.0] - 1.0).max():.3f} m (< 0.05), s_x back in the layer after "
              f"{t[first] - 10.0:.2f} s (< 3), stays {bool(inside[first:].all())}, attitude surfaces in "
              f"their layers from 12 s {attitude_in}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["configs/gains/default.yaml"]))
