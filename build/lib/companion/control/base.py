"""The one small interface every flight controller implements.

The same object runs in the in-process simulation (sim_bridge.runner), over MAVLink
(companion fly) and in the benchmarks. It is pure and synchronous: it owns its estimator
(if any), knows nothing of MAVLink, asyncio or wall-clock time, and is driven only by the
measurement times it is given.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from ..messages import ControlOutput, Measurement, OutputMode, TrajectoryPoint


@runtime_checkable
class FlightController(Protocol):
    #: short name used in tables and on the command line (e.g. "cascaded_pid", "ndi_ftsmc")
    name: str
    #: what update() returns: attitude, rates or actuator setpoints
    output_mode: OutputMode

    def reset(self, meas: Measurement) -> None:
        """Forget all internal state (integrators, observer) and start from ``meas``."""

    def update(self, meas: Measurement, ref: TrajectoryPoint) -> ControlOutput:
        """One control cycle at time ``meas.t_s``. Never raises on finite inputs; on
        non-finite inputs or internal trouble it returns a safe setpoint and reports it in
        ``signals`` (e.g. ``signals["healthy"] = 0.0``)."""
        ...
