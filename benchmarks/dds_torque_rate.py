"""Why `thrust_torque` does not fly through PX4 v1.15's uXRCE-DDS bridge: the NDI-FTSMC's
torque loop (the `actuators` mode, in-process, the emulated vehicle) at the control rate and
round-trip delay of a link. PX4 v1.15's bridge carries vehicle_odometry and the setpoints at
100 Hz (tests/test_px4_companion.py, "dds"), against the 250 Hz the loop is tuned for.

    python benchmarks/dds_torque_rate.py            # nominal, 20 s with take-off, true MSE

Prints one row per (gains, rate, delay): the true-state MSE on x and φ, and the peak tilt;
``default`` is configs/gains/default.yaml's torque loop, ``dds_torque`` the slower one that
`companion fly` takes for thrust_torque and motors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion.control.registry import make_controller
from companion.takeoff import TakeoffSettings
from companion.vehicle import load_vehicle
from sim_bridge.runner import delay_line, mse_table, run_closed_loop
from sim_bridge.scenario import load_scenario


def main() -> None:
    vehicle = load_vehicle("f450")
    print(f"{'gains':>10} {'rate Hz':>8} {'delay':>6} {'x MSE m2':>10} {'phi MSE rad2':>13} {'peak tilt deg':>14}")
    for gains, rate, delays in (("default", 250.0, (0, 1, 2, 3)), ("default", 100.0, (0, 1, 2)),
                                ("dds_torque", 100.0, (0, 1, 2, 3))):
        for d in delays:
            sc = dataclasses.replace(load_scenario("nominal").with_duration(20.0), control_rate_hz=rate)
            ctrl = make_controller("ndi_ftsmc", vehicle, gains, "actuators")
            log = run_closed_loop(sc, ctrl, vehicle, setpoint_transform=delay_line(d) if d else None,
                                  takeoff=TakeoffSettings())
            m = mse_table(log)
            m = m.get("true", m)
            phi, theta = np.asarray(log["euler"][:, 0]), np.asarray(log["euler"][:, 1])
            tilt = np.degrees(np.arccos(np.clip(np.cos(phi) * np.cos(theta), -1, 1)))
            print(f"{gains:>10} {rate:8.0f} {d:6d} {m['x']:10.2e} {m['phi']:13.2e} {float(np.nanmax(tilt)) if tilt.size else math.nan:14.1f}")


if __name__ == "__main__":
    main()
