"""A pilot's RC transmitter as PX4 reads it: PWM channels → sticks and switches → the attitude
reference PX4's Stabilized mode would fly. Pure functions, no I/O.

Transmitter: a FlySky FS-i6 (the paper's, §4.5) in its default AETR order: ch1 roll
(aileron), ch2 pitch (elevator), ch3 throttle, ch4 yaw (rudder), then the switches this
project assigns: ch5 the flight-mode switch (SwC, three positions), ch6 the kill switch
(SwA). PWM 1000..2000 µs, centre 1500.

Normalisation (PX4 v1.15 ``rc_update``): each channel is the piecewise-linear map
{min, trim − dz, trim + dz, max} → {−1, 0, 0, 1}, negated if reversed; roll, pitch, yaw and
throttle are all −1..1 (PX4 reads throttle −1..1 since v1.14; its stick centre is hover).
Mode slot: PX4's formula over 6 slots; a switch is ON above its threshold of (x + 1) / 2.

Stabilized reference (PX4 ``mc_att_control`` ``generate_attitude_setpoint``): the roll and
pitch sticks scale to a tilt vector (roll · MPC_MAN_TILT_MAX, −pitch · MPC_MAN_TILT_MAX)
whose norm is capped at MPC_MAN_TILT_MAX, taken as an axis-angle rotation; the yaw stick
commands a yaw rate (· MPC_MAN_Y_MAX) integrated into the heading setpoint; the throttle
stick maps through PX4's throttle curve (MPC_THR_CURVE 0: MPC_MANTHR_MIN at the bottom,
MPC_THR_HOVER at the centre, MPC_THR_MAX at the top).
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from .config import ConfigError, Field, Schema, load_yaml
from .frames import euler_to_quat, quat_multiply

MODE_SLOTS = 6


@dataclass(frozen=True)
class RcChannel:
    """One channel's calibration (PX4's RCn_MIN / RCn_TRIM / RCn_MAX / RCn_DZ / RCn_REV)."""
    min_us: float = 1000.0
    trim_us: float = 1500.0
    max_us: float = 2000.0
    dz_us: float = 10.0
    reversed: bool = False

    def normalise(self, pwm_us: float) -> float:
        """PX4's interpolateNXY over {min, trim − dz, trim + dz, max} → {−1, 0, 0, 1}."""
        v = float(pwm_us)
        if not math.isfinite(v):
            return 0.0
        lo, hi = self.trim_us - self.dz_us, self.trim_us + self.dz_us
        if v <= self.min_us:
            x = -1.0
        elif v < lo:
            x = -1.0 + (v - self.min_us) / (lo - self.min_us)
        elif v <= hi:
            x = 0.0
        elif v < self.max_us:
            x = (v - hi) / (self.max_us - hi)
        else:
            x = 1.0
        return -x if self.reversed else x

    def pwm(self, x: float) -> int:
        """The PWM a stick at ``x`` (−1..1) sends: the inverse of :meth:`normalise`."""
        x = max(-1.0, min(1.0, -x if self.reversed else x))
        if x < 0.0:
            return int(round(self.trim_us - self.dz_us + x * (self.trim_us - self.dz_us - self.min_us)))
        if x > 0.0:
            return int(round(self.trim_us + self.dz_us + x * (self.max_us - self.trim_us - self.dz_us)))
        return int(round(self.trim_us))


@dataclass(frozen=True)
class RcMap:
    """Which channel (1-based, as PX4's RC_MAP_*) carries what; FS-i6 AETR by default."""
    roll: int = 1
    pitch: int = 2
    throttle: int = 3
    yaw: int = 4
    mode: int = 5              # RC_MAP_FLTMODE
    kill: int = 6              # RC_MAP_KILL_SW
    kill_threshold: float = 0.75       # RC_KILLSWITCH_TH
    channels: tuple[RcChannel, ...] = field(default_factory=lambda: tuple(RcChannel() for _ in range(8)))

    def channel(self, n: int) -> RcChannel:
        return self.channels[n - 1]


FS_I6 = RcMap()


@dataclass(frozen=True)
class Sticks:
    """The pilot's inputs, PX4's manual_control_setpoint and manual_control_switches."""
    roll: float = 0.0          # −1..1, right positive
    pitch: float = 0.0         # −1..1, stick forward positive (nose down)
    yaw: float = 0.0           # −1..1, right positive
    throttle: float = -1.0     # −1..1, centre = hover
    mode_slot: int = 1         # 1..6
    kill: bool = False


def mode_slot(x: float, slots: int = MODE_SLOTS) -> int:
    """PX4's flight-mode slot of a normalised switch value (rc_update UpdateManualSwitches)."""
    half = 1.0 / slots
    lo, hi = -1.05, 1.05
    s = int((((x - lo) * slots) + half) / (hi - lo) + half) + 1
    return max(1, min(slots, s))


def switch_on(x: float, threshold: float) -> bool:
    """PX4 v1.15 ``RCUpdate::getRCSwitchOnOffPosition``: the channel rescaled to 0..1 is ON above
    ``threshold``; a negative threshold inverts the switch (ON below −threshold)."""
    value = 0.5 * x + 0.5
    if threshold < 0.0:
        value = -value
    return value > threshold


def sticks_from_pwm(pwm_us: Sequence[float], rc_map: RcMap = FS_I6) -> Sticks:
    def x(n: int) -> float:
        return rc_map.channel(n).normalise(pwm_us[n - 1]) if 0 < n <= len(pwm_us) else 0.0
    kill = switch_on(x(rc_map.kill), rc_map.kill_threshold) if rc_map.kill else False
    return Sticks(roll=x(rc_map.roll), pitch=x(rc_map.pitch), yaw=x(rc_map.yaw), throttle=x(rc_map.throttle),
                  mode_slot=mode_slot(x(rc_map.mode)) if rc_map.mode else 1, kill=kill)


def pwm_from_sticks(s: Sticks, rc_map: RcMap = FS_I6, n_channels: int = 8) -> list[int]:
    """The PWM channels a transmitter sends for ``s`` (unmapped channels at their trim)."""
    out = [int(round(c.trim_us)) for c in rc_map.channels[:n_channels]]
    for n, v in ((rc_map.roll, s.roll), (rc_map.pitch, s.pitch), (rc_map.yaw, s.yaw), (rc_map.throttle, s.throttle)):
        if 0 < n <= n_channels:
            out[n - 1] = rc_map.channel(n).pwm(v)
    if rc_map.mode:
        # the centre of the slot's range (a three-position switch gives slots 1, 3/4, 6)
        centre = -1.05 + (s.mode_slot - 0.5) * 2.1 / MODE_SLOTS
        out[rc_map.mode - 1] = rc_map.channel(rc_map.mode).pwm(max(-1.0, min(1.0, centre)))
    if rc_map.kill:
        up = s.kill if rc_map.kill_threshold >= 0.0 else not s.kill     # an inverted switch: ON when low
        out[rc_map.kill - 1] = rc_map.channel(rc_map.kill).pwm(1.0 if up else -1.0)
    return out


@dataclass(frozen=True)
class StabilizedParams:
    """PX4 v1.15 defaults of the parameters Stabilized mode maps the sticks with."""
    man_tilt_max_rad: float = math.radians(35.0)     # MPC_MAN_TILT_MAX
    man_yaw_rate_max_rad_s: float = math.radians(150.0)  # MPC_MAN_Y_MAX
    manthr_min: float = 0.08                          # MPC_MANTHR_MIN
    thr_hover: float = 0.5                            # MPC_THR_HOVER (set the vehicle's)
    thr_max: float = 1.0                              # MPC_THR_MAX


def throttle_curve(stick01: float, p: StabilizedParams) -> float:
    """PX4's MPC_THR_CURVE 0: hover thrust at mid-stick, linear on each side."""
    t = max(0.0, min(1.0, stick01))
    if t < 0.5:
        return p.manthr_min + (p.thr_hover - p.manthr_min) * 2.0 * t
    return p.thr_hover + (p.thr_max - p.thr_hover) * (t - 0.5) * 2.0


class StabilizedReference:
    """Sticks → (attitude quaternion, collective thrust) as PX4's Stabilized mode."""

    def __init__(self, params: StabilizedParams | None = None, yaw_rad: float = 0.0):
        self.p = params or StabilizedParams()
        self.yaw_sp_rad = float(yaw_rad)

    def reset(self, yaw_rad: float) -> None:
        self.yaw_sp_rad = float(yaw_rad)

    def update(self, s: Sticks, dt_s: float, yaw_rad: float | None = None
               ) -> tuple[tuple[float, float, float, float], float, float]:
        """(q_sp (w, x, y, z), thrust 0..1, yaw-rate feed-forward rad/s) after ``dt_s``.
        As PX4's mc_att_control, the heading setpoint moves with the yaw stick only while the
        throttle stick is above its bottom 5 % (stick > −0.9); below it, it stays at the
        vehicle's heading ``yaw_rad`` (when given), so a yaw stick held for the arming gesture
        does not wind the heading setpoint up."""
        p = self.p
        if s.throttle > -0.9:
            yaw_rate = s.yaw * p.man_yaw_rate_max_rad_s
            self.yaw_sp_rad = math.remainder(self.yaw_sp_rad + yaw_rate * max(0.0, dt_s), 2.0 * math.pi)
        else:
            yaw_rate = 0.0
            if yaw_rad is not None and math.isfinite(yaw_rad):
                self.yaw_sp_rad = float(yaw_rad)
        vx, vy = s.roll * p.man_tilt_max_rad, -s.pitch * p.man_tilt_max_rad
        n = math.hypot(vx, vy)
        if n > p.man_tilt_max_rad:
            vx, vy = vx * p.man_tilt_max_rad / n, vy * p.man_tilt_max_rad / n
            n = p.man_tilt_max_rad
        if n > 1e-12:
            h = 0.5 * n
            k = math.sin(h) / n
            q_rp = (math.cos(h), vx * k, vy * k, 0.0)
        else:
            q_rp = (1.0, 0.0, 0.0, 0.0)
        q = quat_multiply(euler_to_quat(0.0, 0.0, self.yaw_sp_rad), q_rp)
        return q, throttle_curve(0.5 * (s.throttle + 1.0), p), yaw_rate


# --------------------------------------------------------------------------- stick files
STICK_SCRIPT_SCHEMA = Schema({
    "t_s": Field("float", required=True, min=0.0, max=86400.0),
    "roll": Field("float", default=0.0, min=-1.0, max=1.0),
    "pitch": Field("float", default=0.0, min=-1.0, max=1.0),
    "yaw": Field("float", default=0.0, min=-1.0, max=1.0),
    "throttle": Field("float", default=-1.0, min=-1.0, max=1.0),
    "mode_slot": Field("int", default=1, min=1, max=MODE_SLOTS),
    "kill": Field("bool", default=False),
})


TIME_FROM = ("start", "armed")


class StickTrack:
    """Stick positions over time: each row holds until the next (a pilot's moves are steps).
    A recorded file (CSV) also keeps its raw PWM rows, which :meth:`pwm_at` sends unchanged.

    ``time_from``: what ``t_s`` counts from on a receiver (the bridge): ``start`` = the vehicle's
    time since the bridge started; ``armed`` = since the vehicle first armed, the first row held
    until then (a scripted pilot who waits for the companion to arm the vehicle: the same moves
    at the same instants of the flight however long the autopilot took to boot and align)."""

    def __init__(self, times_s: Sequence[float], sticks: Sequence[Sticks], source: str = "<sticks>",
                 pwm: Sequence[Sequence[int]] | None = None, time_from: str = "start"):
        if not times_s or len(times_s) != len(sticks):
            raise ConfigError(source, None, "a stick track needs at least one row")
        if any(b < a for a, b in zip(times_s, times_s[1:])):
            raise ConfigError(source, None, "stick times must not go backwards")
        if time_from not in TIME_FROM:
            raise ConfigError(source, "time_from", f"must be one of {', '.join(TIME_FROM)}, got {time_from!r}")
        self.times_s = list(times_s)
        self.sticks = list(sticks)
        self.source = source
        self.pwm = [list(r) for r in pwm] if pwm is not None else None
        self.time_from = time_from

    def track_time(self, vehicle_s: float, armed_at_s: float | None) -> float:
        """The track's time at vehicle time ``vehicle_s`` (the vehicle first armed at
        ``armed_at_s``, None = not yet)."""
        if self.time_from == "start":
            return vehicle_s
        if armed_at_s is None:
            return self.times_s[0]
        return self.times_s[0] + max(0.0, vehicle_s - armed_at_s)

    def _index(self, t_s: float) -> int | None:
        if t_s < self.times_s[0]:
            return None
        return max(0, bisect.bisect_right(self.times_s, t_s) - 1)

    def at(self, t_s: float) -> Sticks:
        i = self._index(t_s)
        return self.sticks[i] if i is not None else Sticks()

    def pwm_at(self, t_s: float, rc_map: RcMap = FS_I6, n_channels: int = 8) -> list[int]:
        """The PWM channels a receiver gives at ``t_s``: the recorded row, or the script's
        sticks through the transmitter's calibration (``rc_map``)."""
        i = self._index(t_s)
        if self.pwm is not None and i is not None:
            return list(self.pwm[i])
        return pwm_from_sticks(self.sticks[i] if i is not None else Sticks(), rc_map, n_channels)

    @property
    def duration_s(self) -> float:
        return self.times_s[-1]


def load_stick_track(path: str | Path, rc_map: RcMap = FS_I6) -> StickTrack:
    """A stick script (YAML: ``sticks: [{t_s, roll, pitch, yaw, throttle, mode_slot, kill}, ...]``,
    stick units −1..1) or a recorded stick file (CSV: ``t_s,ch1,ch2,...`` PWM µs, as a receiver
    logs it). ConfigError naming the file, row and column on anything bad."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(path, None, f"cannot read: {exc.strerror or exc}") from None
        rows = list(csv.reader(text.splitlines()))
        if not rows or rows[0][:1] != ["t_s"] or len(rows[0]) < 5:
            raise ConfigError(path, "header", "expected 't_s,ch1,ch2,ch3,ch4[,ch5...]' (PWM in microseconds)")
        times, sticks, pwm = [], [], []
        for n, r in enumerate(rows[1:], 2):
            if not r:
                continue
            try:
                vals = [float(v) for v in r]
            except ValueError:
                raise ConfigError(path, f"row {n}", f"not numbers: {r!r}") from None
            if len(vals) != len(rows[0]) or not all(math.isfinite(v) for v in vals):
                raise ConfigError(path, f"row {n}", f"expected {len(rows[0])} finite numbers, got {r!r}")
            if any(not 800.0 <= v <= 2200.0 for v in vals[1:]):
                raise ConfigError(path, f"row {n}", "PWM out of range 800..2200 us")
            times.append(vals[0])
            sticks.append(sticks_from_pwm(vals[1:], rc_map))
            pwm.append([int(round(v)) for v in vals[1:]])
        return StickTrack(times, sticks, str(path), pwm=pwm)
    data = load_yaml(path)
    items = data.get("sticks") if isinstance(data, dict) else None
    if not isinstance(items, list) or not items:
        raise ConfigError(path, "sticks", "must be a non-empty list of {t_s, roll, pitch, yaw, throttle, mode_slot, kill}")
    unknown = sorted(set(data) - {"sticks", "time_from"})
    if unknown:
        raise ConfigError(path, unknown[0], "unknown key (a stick script has 'sticks' and optionally 'time_from')")
    times, sticks = [], []
    for i, item in enumerate(items):
        d = STICK_SCRIPT_SCHEMA.validate(item, path, f"sticks[{i}].")
        times.append(d["t_s"])
        sticks.append(Sticks(d["roll"], d["pitch"], d["yaw"], d["throttle"], d["mode_slot"], d["kill"]))
    return StickTrack(times, sticks, str(path), time_from=str(data.get("time_from", "start")))


# --------------------------------------------------------------------------- PX4's parameters
#: COM_FLTMODE1..6 values → PX4 mode (manual_control ``navStateFromParam``; -1 = unassigned)
FLTMODE_MODES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
                 6: "ACRO", 7: "OFFBOARD", 8: "STABILIZED", 10: "AUTO_TAKEOFF", 11: "AUTO_LAND"}

#: the PX4 parameters the RC mapping is read from (RCn_* for the mapped channels come on top)
RC_MAP_PARAMS = ("RC_MAP_ROLL", "RC_MAP_PITCH", "RC_MAP_THROTTLE", "RC_MAP_YAW", "RC_MAP_FLTMODE",
                 "RC_MAP_KILL_SW", "RC_KILLSWITCH_TH")
STABILIZED_PARAMS = ("MPC_MAN_TILT_MAX", "MPC_MAN_Y_MAX", "MPC_MANTHR_MIN", "MPC_THR_HOVER", "MPC_THR_MAX")
N_RC_CHANNELS = 8


def rc_channel_params(n: int) -> tuple[str, ...]:
    return (f"RC{n}_MIN", f"RC{n}_TRIM", f"RC{n}_MAX", f"RC{n}_DZ", f"RC{n}_REV")


def rc_map_from_params(get) -> RcMap:
    """PX4's RC mapping and calibration from its parameters (``get(name)`` → value or None
    where unknown: the FS-i6 default is kept). RC_MAP_* = 0 leaves a function unmapped, as in PX4;
    RCn_REV < 0 is a reversed channel."""
    def v(name, default):
        x = get(name)
        return default if x is None else x
    chans = []
    for n in range(1, N_RC_CHANNELS + 1):
        d = RcChannel()
        chans.append(RcChannel(float(v(f"RC{n}_MIN", d.min_us)), float(v(f"RC{n}_TRIM", d.trim_us)),
                               float(v(f"RC{n}_MAX", d.max_us)), float(v(f"RC{n}_DZ", d.dz_us)),
                               float(v(f"RC{n}_REV", 1.0)) < 0.0))
    def ch(name, default):
        n = int(v(name, default))
        return n if 0 <= n <= N_RC_CHANNELS else 0
    return RcMap(roll=ch("RC_MAP_ROLL", FS_I6.roll), pitch=ch("RC_MAP_PITCH", FS_I6.pitch),
                 throttle=ch("RC_MAP_THROTTLE", FS_I6.throttle), yaw=ch("RC_MAP_YAW", FS_I6.yaw),
                 mode=ch("RC_MAP_FLTMODE", FS_I6.mode), kill=ch("RC_MAP_KILL_SW", FS_I6.kill),
                 kill_threshold=float(v("RC_KILLSWITCH_TH", FS_I6.kill_threshold)), channels=tuple(chans))


def stabilized_params_from(get) -> StabilizedParams:
    d = StabilizedParams()
    def v(name, default):
        x = get(name)
        return default if x is None else float(x)
    return StabilizedParams(man_tilt_max_rad=math.radians(v("MPC_MAN_TILT_MAX", math.degrees(d.man_tilt_max_rad))),
                            man_yaw_rate_max_rad_s=math.radians(v("MPC_MAN_Y_MAX",
                                                                  math.degrees(d.man_yaw_rate_max_rad_s))),
                            manthr_min=v("MPC_MANTHR_MIN", d.manthr_min), thr_hover=v("MPC_THR_HOVER", d.thr_hover),
                            thr_max=v("MPC_THR_MAX", d.thr_max))


def sticks_mapped(rc_map: RcMap) -> bool:
    """PX4 takes no manual input before roll, pitch, yaw and throttle are mapped."""
    return all(0 < n <= N_RC_CHANNELS for n in (rc_map.roll, rc_map.pitch, rc_map.yaw, rc_map.throttle))
