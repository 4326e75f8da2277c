"""Inner-loop step responses flown over MAVLink, the same way on real PX4 and on the bridge.

A MAVLink client (:func:`fly_sequence`) takes off in OFFBOARD with SET_ATTITUDE_TARGET (level,
its own altitude hold on the thrust), then flies :data:`STEP_SEQUENCE`: attitude steps (roll,
pitch, yaw) and body-rate doublets (p, q, r), each answered at every ATTITUDE the vehicle sends
(250 Hz asked for), and records ATTITUDE and ATTITUDE_TARGET in vehicle time. The pure part
(:func:`step_metrics`, :func:`compare`) turns two recordings into rise time, overshoot,
settling time and steady error per step, and their differences.

The client needs nothing but MAVLink, so it flies PX4 SIH (real time) and ``sim-bridge run
--lockstep`` (one setpoint per ATTITUDE instant, stamped with its time, steps the bridge)
alike; ``benchmarks/px4_loops.py`` prints the comparison, ``tests/test_px4_loops.py`` holds
the emulation to PX4 with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.frames import euler_to_quat
from companion.app.setpoints import MASK_ATTITUDE, MASK_RATES, IDENTITY_Q

_DEG = math.pi / 180.0
MSG_ATTITUDE = 30
MSG_ATTITUDE_TARGET = 83
MSG_LOCAL_POSITION_NED = 32
PX4_MODE_OFFBOARD = 6     # custom main mode
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


@dataclass(frozen=True)
class Segment:
    """Hold one setpoint for ``duration_s``: kind "att" (roll/pitch/yaw offset from the start
    yaw, rad) or "rate" (body rates, rad/s). ``measure``: the axis (0, 1, 2) whose step into
    this segment is scored, or None."""
    kind: str
    value: tuple[float, float, float]
    duration_s: float
    measure: int | None = None


def _att(r, p, y, d, m=None):
    return Segment("att", (r * _DEG, p * _DEG, y * _DEG), d, m)


def _rate(p, q, r, d, m=None):
    return Segment("rate", (p, q, r), d, m)


STEP_SEQUENCE: tuple[Segment, ...] = (
    _att(0, 0, 0, 3.0),
    _att(15, 0, 0, 2.0, 0), _att(-15, 0, 0, 2.0, 0), _att(0, 0, 0, 2.0, 0),
    _att(0, 15, 0, 2.0, 1), _att(0, -15, 0, 2.0, 1), _att(0, 0, 0, 2.0, 1),
    _att(0, 0, 30, 3.0, 2), _att(0, 0, 0, 3.0, 2),
    # each rate block starts with 0.5 s of zero rates: PX4 takes a moment (its commander's
    # cycle) to switch its control mode from attitude to rates, not to be scored
    _rate(0, 0, 0, 0.5), _rate(1.5, 0, 0, 0.4, 0), _rate(-1.5, 0, 0, 0.4, 0), _rate(0, 0, 0, 0.5, 0),
    _att(0, 0, 0, 2.0),
    _rate(0, 0, 0, 0.5), _rate(0, 1.5, 0, 0.4, 1), _rate(0, -1.5, 0, 0.4, 1), _rate(0, 0, 0, 0.5, 1),
    _att(0, 0, 0, 2.0),
    _rate(0, 0, 0, 0.5), _rate(0, 0, 1.0, 1.0, 2), _rate(0, 0, -1.0, 1.0, 2), _rate(0, 0, 0, 0.5, 2),
    _att(0, 0, 0, 2.0),
)
AXES = ("roll", "pitch", "yaw")
RATE_AXES = ("p", "q", "r")


@dataclass
class Recording:
    """What the vehicle said, in vehicle time (s since the sequence started)."""
    t_s: list[float] = field(default_factory=list)
    euler_rad: list[tuple[float, float, float]] = field(default_factory=list)
    rates_rad_s: list[tuple[float, float, float]] = field(default_factory=list)
    target_t_s: list[float] = field(default_factory=list)
    target_rates_rad_s: list[tuple[float, float, float]] = field(default_factory=list)
    target_thrust: list[float] = field(default_factory=list)
    yaw0_rad: float = 0.0
    statustext: list[str] = field(default_factory=list)

    def arrays(self):
        t = np.asarray(self.t_s)
        e = np.asarray(self.euler_rad).reshape(-1, 3)
        e[:, 2] = np.unwrap(e[:, 2]) - self.yaw0_rad
        e[:, 2] = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
        return t, e, np.asarray(self.rates_rad_s).reshape(-1, 3)


def segment_starts(seq=STEP_SEQUENCE) -> list[float]:
    out, t = [], 0.0
    for s in seq:
        out.append(t)
        t += s.duration_s
    return out


def setpoint_at(t_s: float, seq=STEP_SEQUENCE) -> Segment | None:
    for s, t0 in zip(seq, segment_starts(seq)):
        if t_s < t0 + s.duration_s:
            return s
    return None


# --------------------------------------------------------------------------------------
# Metrics (pure)

@dataclass(frozen=True)
class StepMetrics:
    name: str             # e.g. "roll 0->15 deg"
    rise_s: float         # 10 % -> 90 % of the step
    overshoot_pct: float  # peak beyond the target, % of the step
    settling_s: float     # from the step until it stays within 5 % of the step of the target
    steady_error: float   # mean (target - response) over the last 0.2 s, in the step's unit (deg, rad/s)


def _one_step(t, y, y0, y1, t0, t1, name, scale) -> StepMetrics:
    sel = (t >= t0) & (t < t1)
    tt, yy = t[sel] - t0, y[sel]
    a = y1 - y0
    if len(tt) < 5 or abs(a) < 1e-9:
        return StepMetrics(name, math.nan, math.nan, math.nan, math.nan)
    r = (yy - y0) / a

    def first(th):
        k = np.nonzero(r >= th)[0]
        return tt[k[0]] if len(k) else math.nan

    rise = first(0.9) - first(0.1)
    over = max(0.0, float(r.max()) - 1.0) * 100.0
    out = np.nonzero(np.abs(r - 1.0) > 0.05)[0]
    settle = math.nan if len(out) and out[-1] == len(r) - 1 else (tt[out[-1] + 1] if len(out) else 0.0)
    last = tt >= tt[-1] - 0.2
    sse = float(np.mean(y1 - yy[last])) * scale
    return StepMetrics(name, float(rise), over, float(settle), sse)


def step_metrics(rec: Recording, seq=STEP_SEQUENCE) -> list[StepMetrics]:
    """Rise, overshoot, settling and steady error of every scored step of ``seq``."""
    t, e, w = rec.arrays()
    out = []
    starts = segment_starts(seq)
    for i, s in enumerate(seq):
        if s.measure is None or i == 0:
            continue
        ax = s.measure
        prev = seq[i - 1]
        t0, t1 = starts[i], starts[i] + s.duration_s
        if s.kind == "att":
            y0 = prev.value[ax] if prev.kind == "att" else 0.0
            name = f"{AXES[ax]} {y0 / _DEG:+.0f}->{s.value[ax] / _DEG:+.0f} deg"
            out.append(_one_step(t, e[:, ax], y0, s.value[ax], t0, t1, name, 1.0 / _DEG))
        else:
            y0 = prev.value[ax] if prev.kind == "rate" else 0.0
            name = f"{RATE_AXES[ax]} {y0:+.1f}->{s.value[ax]:+.1f} rad/s"
            out.append(_one_step(t, w[:, ax], y0, s.value[ax], t0, t1, name, 1.0))
    return out


def response_difference(a: Recording, b: Recording, seq=STEP_SEQUENCE) -> list[tuple[str, float]]:
    """Per scored step: RMS of (response a − response b) over the step's segment, on a's
    time grid, as a fraction of the step's size. 0 = the same response."""
    ta, ea, wa = a.arrays()
    tb, eb, wb = b.arrays()
    out = []
    starts = segment_starts(seq)
    for m, (i, s) in zip(step_metrics(a, seq), ((i, s) for i, s in enumerate(seq) if s.measure is not None and i)):
        ax = s.measure
        t0, t1 = starts[i], starts[i] + s.duration_s
        ya, yb = (ea[:, ax], eb[:, ax]) if s.kind == "att" else (wa[:, ax], wb[:, ax])
        prev = seq[i - 1]
        y0 = prev.value[ax] if prev.kind == s.kind else 0.0
        amp = abs(s.value[ax] - y0)
        sel = (ta >= t0) & (ta < t1)
        if sel.sum() < 5 or len(tb) < 5:
            out.append((m.name, math.nan))
            continue
        d = ya[sel] - np.interp(ta[sel], tb, yb)
        out.append((m.name, float(np.sqrt(np.mean(d * d)) / amp)))
    return out


def mean_rise_by_axis(metrics: list[StepMetrics]) -> dict[str, float]:
    """Mean rise time per step family ("roll", "pitch", "yaw", "p", "q", "r")."""
    out: dict[str, list[float]] = {}
    for m in metrics:
        out.setdefault(m.name.split()[0], []).append(m.rise_s)
    return {k: float(np.mean(v)) for k, v in out.items()}


def format_table(label_a: str, ma: list[StepMetrics], label_b: str, mb: list[StepMetrics],
                 diff: list[tuple[str, float]] | None = None) -> str:
    """A markdown table: each step, PX4 vs the other, and their RMS response difference."""
    head = (f"| step | rise ms {label_a} / {label_b} | overshoot % | settling ms (5 %) | steady error |"
            + (" RMS diff (of step) |" if diff else ""))
    lines = [head, "|" + "---|" * (5 + (1 if diff else 0))]
    for k, (x, y) in enumerate(zip(ma, mb)):
        f = lambda v, s=1000.0: "—" if not math.isfinite(v) else f"{v * s:.0f}"
        row = (f"| {x.name} | {f(x.rise_s)} / {f(y.rise_s)} | {x.overshoot_pct:.0f} / {y.overshoot_pct:.0f} | "
               f"{f(x.settling_s)} / {f(y.settling_s)} | {x.steady_error:+.2f} / {y.steady_error:+.2f} |")
        if diff:
            row += f" {diff[k][1]:.3f} |"
        lines.append(row)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# The MAVLink client (thin asyncio shell)

class FlightError(RuntimeError):
    pass


HOVER_ALT_M = 10.0


async def _command(link, target, cmd, *params, timeout_s=5.0):
    p = list(params) + [0.0] * (7 - len(params))
    link.send(link.mav.command_long_encode(target[0], target[1], cmd, 0, *p))
    ack = await link.recv_match("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
    return None if ack is None else ack.result


async def fly_sequence(link, *, hover_thrust: float, seq=STEP_SEQUENCE, target=(1, 1),
                       climb_timeout_s: float = 60.0) -> Recording:
    """Arm in OFFBOARD, climb to HOVER_ALT_M, fly ``seq``, land back with thrust down; the
    recording. Every ATTITUDE is answered with one SET_ATTITUDE_TARGET stamped with its time.

    The client's thrust holds altitude (a PD on LOCAL_POSITION_NED, tilt-compensated) around
    ``hover_thrust``; it is the same on both vehicles and slow (1 rad/s) next to the attitude loops.
    """
    mav = link.mav
    rec = Recording()
    state = {"z": 0.0, "vz": 0.0, "t_att_ms": None, "mode_ok": False, "armed": False}
    sysid, compid = target

    def setpoint_msg(t_ms, seg_kind, value, yaw0, euler, h_ref):
        # altitude hold: up acceleration command -> thrust, tilt-compensated
        h, vh = -state["z"], -state["vz"]
        a_up = 1.0 * (h_ref - h) + 1.8 * (0.0 - vh)
        a_up = max(-3.0, min(3.0, a_up))
        c = max(0.5, math.cos(euler[0]) * math.cos(euler[1]))
        thrust = max(0.05, min(0.9, hover_thrust * (1.0 + a_up / 9.80665) / c))
        if seg_kind == "att":
            q = euler_to_quat(value[0], value[1], yaw0 + value[2])
            return mav.set_attitude_target_encode(t_ms, sysid, compid, MASK_ATTITUDE, q, 0, 0, 0, thrust)
        return mav.set_attitude_target_encode(t_ms, sysid, compid, MASK_RATES, IDENTITY_Q, *value, thrust)

    async def next_attitude(timeout_s=2.0):
        while True:
            m = await link.recv(timeout_s)
            if m is None:
                raise FlightError("no ATTITUDE from the vehicle within 2 s")
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                state["z"], state["vz"] = m.z, m.vz
            elif kind == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == compid:
                state["mode_ok"] = (m.custom_mode >> 16) & 0xFF == PX4_MODE_OFFBOARD
                state["armed"] = bool(m.base_mode & 128)
            elif kind == "STATUSTEXT":
                rec.statustext.append(m.text)
            elif kind == "ATTITUDE_TARGET" and state.get("t_seq0") is not None:
                rec.target_t_s.append(m.time_boot_ms * 1e-3 - state["t_seq0"])
                rec.target_rates_rad_s.append((m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate))
                rec.target_thrust.append(m.thrust)
            elif kind == "ATTITUDE":
                return m

    # streams: ATTITUDE at 250 Hz, ATTITUDE_TARGET and LOCAL_POSITION_NED at 50 Hz
    for msg_id, us in ((MSG_ATTITUDE, 4000), (MSG_ATTITUDE_TARGET, 20000), (MSG_LOCAL_POSITION_NED, 20000)):
        link.send(mav.command_long_encode(sysid, compid, 511, 0, msg_id, us, 0, 0, 0, 0, 0))
    # first answer: a level setpoint at zero thrust (also starts a lockstep bridge)
    link.send(mav.set_attitude_target_encode(0, sysid, compid, MASK_ATTITUDE, IDENTITY_Q, 0, 0, 0, 0.0))
    m = await next_attitude(10.0)
    yaw0 = m.yaw
    t_start = m.time_boot_ms
    n = 0
    phase = "ground"
    h_ref = 0.0
    t_climb = None
    while True:
        t_ms = m.time_boot_ms
        euler = (m.roll, m.pitch, m.yaw)
        n += 1
        if n % 250 == 1:   # ~1 Hz: PX4 wants to see its offboard peer (a lockstep bridge: no extra step)
            link.send(mav.heartbeat_encode(18, 8, 0, 0, 0))   # MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID
        if phase == "ground":
            link.send(mav.set_attitude_target_encode(t_ms, sysid, compid, MASK_ATTITUDE,
                                                     euler_to_quat(0, 0, yaw0), 0, 0, 0, 0.0))
            if t_ms - t_start > 1500 and n % 25 == 0:
                if not state["mode_ok"]:
                    link.send(mav.command_long_encode(sysid, compid, 176, 0, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                      PX4_MODE_OFFBOARD, 0, 0, 0, 0, 0))
                elif not state["armed"]:
                    link.send(mav.command_long_encode(sysid, compid, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                else:
                    phase, t_climb = "climb", t_ms
            if t_ms - t_start > 20000:
                raise FlightError(f"could not arm in OFFBOARD within 20 s; vehicle said: {rec.statustext[-5:]}")
        elif phase == "climb":
            h_ref = min(HOVER_ALT_M, 1.5 * (t_ms - t_climb) * 1e-3)
            link.send(setpoint_msg(t_ms, "att", (0.0, 0.0, 0.0), yaw0, euler, h_ref))
            if h_ref >= HOVER_ALT_M and abs(-state["z"] - HOVER_ALT_M) < 0.5 and abs(state["vz"]) < 0.3:
                phase = "seq"
                state["t_seq0"] = t_ms * 1e-3
                rec.yaw0_rad = yaw0
            if (t_ms - t_climb) * 1e-3 > climb_timeout_s:
                raise FlightError(f"did not reach {HOVER_ALT_M} m (z {state['z']:.1f}); vehicle said: "
                                  f"{rec.statustext[-5:]}")
            if not state["armed"] and (t_ms - t_climb) > 2000:
                raise FlightError(f"disarmed during the climb; vehicle said: {rec.statustext[-5:]}")
        else:
            ts = t_ms * 1e-3 - state["t_seq0"]
            seg = setpoint_at(ts, seq)
            if seg is None:
                break
            rec.t_s.append(ts)
            rec.euler_rad.append(euler)
            rec.rates_rad_s.append((m.rollspeed, m.pitchspeed, m.yawspeed))
            link.send(setpoint_msg(t_ms, seg.kind, seg.value, yaw0, euler, HOVER_ALT_M))
        m = await next_attitude()
    # done: back to level; the caller stops the vehicle (PX4: land/kill, bridge: stop)
    return rec


def sih_params_for(vehicle) -> dict[str, float]:
    """PX4 SIH parameters that make its plant the vehicle file's, beyond what the launcher's
    --f450 sets (mass, inertia, arm, rotor thrust, motor time constant): the rotors' yaw torque
    (SIH_Q_MAX, default 0.1 N m, the F450 makes 0.81), the rotational damping and linear drag."""
    return {
        "SIH_Q_MAX": round(vehicle.rotor_thrust_max_n * vehicle.torque_to_thrust_m, 4),
        "SIH_KDW": vehicle.rotational_damping_n_m_s[0],
        "SIH_KDV": vehicle.drag_linear_n_s_m[0],
    }


#: the bridge's vehicle for the comparison: the F450 as SIH models it
BRIDGE_VEHICLE = "f450_sih"


async def record_px4(hover_thrust: float) -> Recording:
    """Fly the sequence on the PX4 SITL running here (it sends to UDP 14540); PX4 is left
    flying in OFFBOARD-loss failsafe (the caller stops it)."""
    from companion.link import MavlinkLink
    from .px4_sitl import OFFBOARD_UDP_PORT

    link = await MavlinkLink.open(f"udpin://0.0.0.0:{OFFBOARD_UDP_PORT}", source_system=255, source_component=190)
    try:
        if await link.recv_match("HEARTBEAT", 10.0) is None:
            raise FlightError(f"no HEARTBEAT from PX4 on UDP {OFFBOARD_UDP_PORT}")
        return await fly_sequence(link, hover_thrust=hover_thrust)
    finally:
        await link.close()


async def record_bridge(hover_thrust: float, extra_args=(), vehicle: str = BRIDGE_VEHICLE) -> Recording:
    """Fly the sequence on ``sim-bridge run --lockstep --scenario hover --vehicle VEHICLE``
    (f450_sih: PX4 SIH's plant; f450: the plant PX4 flies through ``sim-bridge hil``)."""
    from .bridge.harness import BridgeProcess

    async with BridgeProcess(["--lockstep", "--scenario", "hover", "--vehicle", vehicle, *extra_args]) as br:
        return await fly_sequence(br.client, hover_thrust=hover_thrust)
