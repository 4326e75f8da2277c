"""Controller registry: name → factory(vehicle_params, gains_path, output_mode) → FlightController.

``sim-bridge evaluate`` flies every registered controller (or the one named) on the same
seeded flights. To add a controller, add one line to CONTROLLERS. Factories import lazily,
so a controller whose dependencies are missing does not break the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from companion.control.base import FlightController
from companion.messages import OutputMode
from companion.vehicle import VehicleParams

ControllerFactory = Callable[[VehicleParams, "str | Path | None", OutputMode], FlightController]


def _cascaded_pid(vehicle: VehicleParams, gains_path: str | Path | None, output_mode: OutputMode) -> FlightController:
    # PX4's defaults. ``gains_path`` configures the NDI-FTSMC controllers (configs/gains/), not
    # this baseline; PX4 parameter files for it load with Px4Gains.load().
    from companion.control.cascaded_pid import CascadedPid

    return CascadedPid(vehicle, output_mode)


CONTROLLERS: dict[str, ControllerFactory] = {
    "cascaded_pid": _cascaded_pid,
    "ndi_ftsmc": lambda v, g, m: __import__("companion.control.ndi_ftsmc", fromlist=["_"]).make_ndi_ftsmc(v, g, m, "mlnn"),
    "ndi_ftsmc_slnn": lambda v, g, m: __import__("companion.control.ndi_ftsmc", fromlist=["_"]).make_ndi_ftsmc(v, g, m, "slnn"),
}


def make_controller(name: str, vehicle: VehicleParams, gains_path: str | Path | None = None,
                    output_mode: OutputMode | str = OutputMode.ACTUATORS) -> FlightController:
    """Build a registered controller; KeyError (with the known names) if there is none."""
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise KeyError(f"controller {name!r} unknown; known: {', '.join(CONTROLLERS)}") from None
    return factory(vehicle, gains_path, OutputMode(output_mode))
