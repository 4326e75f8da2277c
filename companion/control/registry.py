"""Controller registry: name → factory(vehicle_params, gains_path, output_mode) → FlightController.

``companion fly --controller NAME`` builds its controller here, and ``sim-bridge evaluate``
flies every registered controller (or the one named) on the same seeded flights. To add a
controller, add one line to CONTROLLERS. Factories import lazily, so a controller whose
dependencies are missing does not break the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..messages import OutputMode
from ..vehicle import VehicleParams
from .base import FlightController

ControllerFactory = Callable[[VehicleParams, "str | Path | None", OutputMode], FlightController]


def _cascaded_pid(vehicle: VehicleParams, gains_path: str | Path | None, output_mode: OutputMode) -> FlightController:
    # PX4's defaults. ``gains_path`` configures the NDI-FTSMC controllers (configs/gains/), not
    # this baseline; PX4 parameter files for it load with Px4Gains.load().
    from .cascaded_pid import CascadedPid

    return CascadedPid(vehicle, output_mode)


def _ndi_ftsmc(variant: str) -> ControllerFactory:
    def factory(vehicle: VehicleParams, gains_path: str | Path | None, output_mode: OutputMode) -> FlightController:
        from .ndi_ftsmc import make_ndi_ftsmc

        return make_ndi_ftsmc(vehicle, gains_path, output_mode, variant)
    return factory


CONTROLLERS: dict[str, ControllerFactory] = {
    "cascaded_pid": _cascaded_pid,
    "ndi_ftsmc": _ndi_ftsmc("mlnn"),          # the paper's method: MLNN observer + NDI-FTSMC
    "ndi_ftsmc_slnn": _ndi_ftsmc("slnn"),     # the same controller on the single-layer observer
}


def make_controller(name: str, vehicle: VehicleParams, gains_path: str | Path | None = None,
                    output_mode: OutputMode | str = OutputMode.ACTUATORS) -> FlightController:
    """Build a registered controller; KeyError (with the known names) if there is none."""
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise KeyError(f"controller {name!r} unknown; known: {', '.join(CONTROLLERS)}") from None
    return factory(vehicle, gains_path, OutputMode(output_mode))
