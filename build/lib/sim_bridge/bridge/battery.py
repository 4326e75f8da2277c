"""The simulated battery: a LiPo pack drained by the rotors' power.

Open-circuit cell voltage linear in the state of charge between BAT1_V_EMPTY and
BAT1_V_CHARGED (PX4's own voltage-based estimate assumes the same line), minus the
internal-resistance drop. The current is the electrical power of the four rotors (ideal
momentum-theory induced power over a figure of merit) plus the avionics, divided by the
pack voltage. With PX4 SITL's SIM_BAT_DRAIN > 0 the charge instead falls linearly to empty
in that many seconds; SIM_BAT_MIN_PCT is a floor, as in PX4 SITL (default 50 %).
"""

from __future__ import annotations

import math

AIR_DENSITY_KG_M3 = 1.225
PROP_RADIUS_M = 0.127          # 10-inch propellers of the F450
FIGURE_OF_MERIT = 0.6          # rotor + motor + ESC efficiency in hover
AVIONICS_W = 5.0


class Battery:
    def __init__(self, params, start_fraction: float = 1.0):
        self.params = params        # a ParamStore (BAT1_*, SIM_BAT_*)
        self.fraction = min(1.0, max(0.0, start_fraction))
        self.consumed_mah = 0.0
        self.current_a = 0.0
        self.voltage_v = self._ocv()
        self._k = 1.0 / (math.sqrt(2.0 * AIR_DENSITY_KG_M3 * math.pi * PROP_RADIUS_M ** 2) * FIGURE_OF_MERIT)

    def _ocv(self) -> float:
        p = self.params
        n = p["BAT1_N_CELLS"]
        return n * (p["BAT1_V_EMPTY"] + (p["BAT1_V_CHARGED"] - p["BAT1_V_EMPTY"]) * self.fraction)

    @property
    def cells(self) -> int:
        return int(self.params["BAT1_N_CELLS"])

    def update(self, dt_s: float, rotor_thrusts_n, armed: bool) -> None:
        p = self.params
        power = AVIONICS_W
        if armed:
            k = self._k
            power += sum(k * t * math.sqrt(t) for t in rotor_thrusts_n if t > 0.0)
        ocv = self._ocv()
        r = p["BAT1_R_INTERNAL"] * p["BAT1_N_CELLS"]
        self.current_a = power / max(ocv, 1.0)
        self.voltage_v = ocv - r * self.current_a
        cap = p["BAT1_CAPACITY"]
        self.consumed_mah += self.current_a * dt_s / 3.6
        floor = p["SIM_BAT_MIN_PCT"] / 100.0
        drain = p["SIM_BAT_DRAIN"]
        if drain > 0.0:
            df = dt_s / drain
        elif cap > 0.0:
            df = self.current_a * dt_s / 3.6 / cap
        else:
            df = 0.0
        if self.fraction > floor:
            self.fraction = max(floor, self.fraction - df)

    def time_remaining_s(self) -> int:
        cap = self.params["BAT1_CAPACITY"]
        if cap <= 0 or self.current_a <= 0.1:
            return 0
        return int(self.fraction * cap * 3.6 / self.current_a)
