"""Does the PX4 the companion flies fit the vehicle its model is of? A pure check of PX4's
parameters against the vehicle file and what the companion's model of PX4 assumes.

In ``attitude`` and ``rates`` modes PX4's rate loop and control allocator sit inside the
companion's loops: the NDI-FTSMC's PX4-mode gains were picked, and its observer's model of PX4
(``model.observer_torque: px4_model``) is built, for PX4's default rate-loop gains
(:class:`~companion.control.cascaded_pid.Px4Gains`) and an allocator of *this vehicle's*
rotors (:class:`~companion.control.px4_loops.Px4Allocator`). PX4 SITL's own airframe (10016,
iris) flown on the F450 physics is the case this guards against: its rotor positions make
PX4's allocator give the F450 0.70 of the roll torque the model expects and roll it with
every yaw command (0.17), and its hover thrust (0.5) is not the F450's (0.31).

Rules (``TOLERANCE`` = 10 %: a design bound, not a measured stability margin. A loop-gain
error of that size is of the order of the plant variations the controller is tested against,
Cases B and C's 10 and 15 %, and it adds to them):

* **allocation** (attitude, rates; refused): CA_AIRFRAME 0 (multicopter), CA_ROTOR_COUNT 4, and
  what PX4's allocator (:func:`~companion.control.px4_loops.px4_allocation_mix` of
  CA_ROTORn_PX/PY/KM/CT) makes of a unit roll, pitch, yaw and thrust command on this vehicle's
  rotors, against what the allocator of the vehicle's own geometry makes: every axis within
  ±TOLERANCE, every cross-coupling below TOLERANCE. PX4 normalises its allocation, so a
  geometry that differs only in scale (SIH's and airframe 4001's ±1 m, KM 0.05) fits. A
  finding names the rotor positions that differ from the vehicle's, and KM, CT where they
  differ in shape.
* **rate loop** (attitude, rates; refused): per axis PX4's gains as it uses them, K·P, K·I, K·D
  (MC_*RATE_K times MC_*RATE_P/I/D) within ±TOLERANCE of the model's, and MC_*RATE_FF within
  TOLERANCE × the model's K·P (feed-forward and P act on rates alike); a zero D of the model
  (yaw) allows TOLERANCE × K·P / (2π IMU_DGYRO_CUTOFF), the D term's weight against P at the
  highest frequency its own low pass lets through. Warned: MC_*R_INT_LIM, IMU_GYRO_CUTOFF,
  IMU_DGYRO_CUTOFF beyond ±TOLERANCE, MC_AIRMODE other than the model's.
* **attitude loop** (attitude mode only, where PX4 runs it; refused): MC_ROLL_P, MC_PITCH_P,
  MC_YAW_P, MC_YAW_WEIGHT within ±TOLERANCE; MC_*RATE_MAX (PX4 clips the attitude loop's rate
  command there) not below the model's by more than TOLERANCE (above: a warning). In rates mode
  PX4 does not clip offboard rate setpoints (mc_rate_control), so they are not read.
* **hover thrust** (every mode; refused): MPC_THR_HOVER within the hover thrust the vehicle can
  have under the paper's largest parameter variation (Case C, 15 %: mass up and thrust down, or
  the reverse): [h / 1.353, h × 1.353] of the vehicle file's h = m g / T_max. Beyond it the two
  disagree by more than the controller is designed to absorb: PX4 is set up for another airframe,
  or the vehicle file is not this vehicle's (the companion's thrust is the vehicle file's; PX4's
  own modes, the companion's safe action and PX4's offboard-loss failsafe, start from PX4's and
  its hover-thrust estimator corrects it only in flight).
* **tilt** (every mode; warned): MPC_TILTMAX_AIR, PX4's tilt in those modes, not below the
  companion's own ``limits.tilt_max_deg``: PX4 taking over in the wind the companion was holding
  could not hold it.
* **offboard loss on the torque path** (thrust_torque, motors; refused): COM_OF_LOSS_T at most
  ``TORQUE_PATH_MAX_OF_LOSS_S``. Those setpoints are torques or motor commands: when they stop
  PX4 holds its last motor outputs open-loop until its failsafe (measured, below). (Rates
  setpoints are held too, and PX4's rate loop keeps turning at them: 19-54 deg of tilt at
  PX4's takeover after 1 s, 3-15 at 0.5 s (benchmarks/px4_offboard_loss.py); not checked here,
  docs/companion.md.)

Not checked: THR_MDL_FAC (it describes the ESCs, which the vehicle file does not: its model is
the thrust-linear ESC that a tuned THR_MDL_FAC gives) and the rotors' axes CA_ROTORn_AX/AY/AZ
(taken as PX4's default, straight up).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from .control.cascaded_pid import Px4Gains
from .control.px4_loops import px4_allocation_mix, rotor_effectiveness
from .messages import DDS_ACTUATOR_OUTPUTS
from .mixer import px4_rotor_geometry
from .vehicle import VehicleParams

TOLERANCE = 0.10
#: the longest offboard-loss time (COM_OF_LOSS_T) the torque path (outputs thrust_torque,
#: motors) flies with: when its setpoints stop, PX4 holds its last motor outputs open-loop until
#: the failsafe, which comes ~0.1 s after COM_OF_LOSS_T; on PX4 SIH the F450 was inverted
#: (126-167 deg) at COM_OF_LOSS_T 1 s, 6-18 deg after 0.2 s (2026-12-24, 5 flights), and with
#: COM_OF_LOSS_T 0.2 PX4 took it over level (8 deg at most)
TORQUE_PATH_MAX_OF_LOSS_S = 0.2
#: the paper's largest parameter variation (Case C): mass up, thrust coefficient down
DESIGN_VARIATION = 0.15
HOVER_FACTOR = (1.0 + DESIGN_VARIATION) / (1.0 - DESIGN_VARIATION)
#: a rotor position differing from the vehicle's by more than this fraction of the arm's
#: l/√2 (KM, CT: of their median, in shape) is named in an allocation finding
NAME_THRESHOLD = 0.02
REFUSE, WARN = "refuse", "warn"

AXES = (("ROLL", "RR"), ("PITCH", "PR"), ("YAW", "YR"))
N_ROTORS = 4


@dataclass(frozen=True)
class Finding:
    """One way PX4's parameters do not fit: the parameters, their values (None: not readable),
    what fits and why it matters."""
    action: str                          # REFUSE or WARN
    names: tuple[str, ...]
    values: tuple[float | None, ...]
    expected: str
    why: str
    effect: dict = field(default_factory=dict, compare=False)

    def text(self) -> str:
        got = ", ".join(f"{n} = {_fmt(v)}" for n, v in zip(self.names, self.values))
        return f"{got}: {self.expected} ({self.why})"


def _fmt(v: float | None) -> str:
    if v is None:
        return "not readable"
    return f"{v:.4g}"


def params_needed(output_mode: str) -> tuple[str, ...]:
    """The PX4 parameters the check reads for this output mode."""
    names = ["MPC_THR_HOVER", "MPC_TILTMAX_AIR"]
    if output_mode in DDS_ACTUATOR_OUTPUTS:
        names += ["COM_OF_LOSS_T"]
    if output_mode in ("attitude", "rates", "thrust_torque"):
        names += ["CA_AIRFRAME", "CA_ROTOR_COUNT"]
        for i in range(N_ROTORS):
            names += [f"CA_ROTOR{i}_{k}" for k in ("PX", "PY", "KM", "CT")]
    if output_mode in ("attitude", "rates"):
        for axis, lim in AXES:
            names += [f"MC_{axis}RATE_{k}" for k in ("P", "I", "D", "FF", "K")] + [f"MC_{lim}_INT_LIM"]
        names += ["IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "MC_AIRMODE"]
    if output_mode == "attitude":
        names += [f"MC_{axis}_P" for axis, _ in AXES] + ["MC_YAW_WEIGHT"]
        names += [f"MC_{axis}RATE_MAX" for axis, _ in AXES]
    return tuple(names)


def check_autopilot_params(params: Mapping[str, float | None], vehicle: VehicleParams, output_mode: str,
                           tilt_max_deg: float | None = None, model: Px4Gains | None = None) -> list[Finding]:
    """Every finding for PX4's ``params`` (name → value, None or absent: not readable) against
    ``vehicle`` for ``output_mode``; ``tilt_max_deg`` the controller's own tilt limit (None:
    not checked); ``model`` what the companion's model of PX4 assumes (PX4's defaults)."""
    model = model or Px4Gains()
    m = {f.name.upper(): getattr(model, f.name) for f in fields(model)}
    out: list[Finding] = []

    def get(name):
        v = params.get(name)
        return None if v is None or not math.isfinite(float(v)) else float(v)

    def unreadable(names, action, expected, why) -> bool:
        vals = tuple(get(n) for n in names)
        if any(v is None for v in vals):
            out.append(Finding(action, tuple(names), vals, expected, f"not readable; {why}"))
            return True
        return False

    def relative(name, want, action, why, tol=TOLERANCE):
        if unreadable([name], action, f"expected {want:.4g} ± {tol:.0%}", why):
            return
        v = get(name)
        if abs(v - want) > tol * abs(want):
            out.append(Finding(action, (name,), (v,), f"expected {want:.4g} ± {tol:.0%}", why))

    # hover thrust (every mode)
    h = vehicle.hover_thrust_normalised
    lo, hi = h / HOVER_FACTOR, h * HOVER_FACTOR
    hover_why = (f"the hover thrust of {vehicle.name} (m g / T_max = {h:.3f}) under up to "
                 f"{DESIGN_VARIATION:.0%} parameter variation: beyond it PX4 is set up for another airframe or "
                 f"the vehicle file is not this vehicle's; the companion's thrust is the vehicle file's, PX4's "
                 f"own modes (the companion's safe action, its offboard-loss failsafe) start from PX4's")
    if not unreadable(["MPC_THR_HOVER"], REFUSE, f"expected {lo:.3f}..{hi:.3f}", hover_why):
        v = get("MPC_THR_HOVER")
        if not lo <= v <= hi:
            out.append(Finding(REFUSE, ("MPC_THR_HOVER",), (v,), f"expected {lo:.3f}..{hi:.3f}", hover_why))
    # tilt (every mode)
    if tilt_max_deg is not None:
        tilt_why = (f"PX4 taking over (the safe action, a failsafe) tilts at most this, the companion flies up to "
                    f"{tilt_max_deg:g} deg (limits.tilt_max_deg): in the wind it held PX4 may not hold")
        if not unreadable(["MPC_TILTMAX_AIR"], WARN, f"expected >= {tilt_max_deg:g} deg", tilt_why):
            v = get("MPC_TILTMAX_AIR")
            if v < tilt_max_deg:
                out.append(Finding(WARN, ("MPC_TILTMAX_AIR",), (v,), f"expected >= {tilt_max_deg:g} deg", tilt_why))
    # the torque path's offboard loss (thrust_torque, motors)
    if output_mode in DDS_ACTUATOR_OUTPUTS:
        loss_why = ("PX4 holds the last motor outputs open-loop until its offboard-loss failsafe when the "
                    "companion's torque or motor setpoints stop (a companion that died or hung): on PX4 SIH "
                    "the F450 was on its back 1 s later, 6-18 deg tilted after 0.2 s")
        want = f"expected <= {TORQUE_PATH_MAX_OF_LOSS_S:g} s for output {output_mode}"
        if not unreadable(["COM_OF_LOSS_T"], REFUSE, want, loss_why):
            v = get("COM_OF_LOSS_T")
            if v > TORQUE_PATH_MAX_OF_LOSS_S + 1e-6:
                out.append(Finding(REFUSE, ("COM_OF_LOSS_T",), (v,), want, loss_why))
    if output_mode not in ("attitude", "rates", "thrust_torque"):
        return out
    # PX4's allocator turns the rate loop's torques, or the companion's (thrust_torque), into
    # motor commands with its own geometry
    out += _allocation(params, vehicle, get)
    if output_mode == "thrust_torque":
        return out
    # the rate loop, as PX4 uses its gains (MulticopterRateControl: K ⊙ P, K ⊙ I, K ⊙ D; FF alone)
    rate_why = ("PX4's rate loop inside the companion's: its PX4-mode gains and its model of PX4 assume "
                "PX4's defaults (companion.control.cascaded_pid.Px4Gains)")
    dgyro = m["IMU_DGYRO_CUTOFF"]
    for axis, lim in AXES:
        k_name = f"MC_{axis}RATE_K"
        names = [f"MC_{axis}RATE_{t}" for t in ("P", "I", "D", "FF")] + [k_name]
        kp_model = m[k_name] * m[f"MC_{axis}RATE_P"]
        if unreadable(names, REFUSE, "PX4's defaults", rate_why):
            continue
        k = get(k_name)
        for term in ("P", "I", "D"):
            name = f"MC_{axis}RATE_{term}"
            want = m[k_name] * m[name]
            tol = TOLERANCE * abs(want)
            if term == "D" and want == 0.0:
                tol = TOLERANCE * kp_model / (2.0 * math.pi * dgyro)
            got = k * get(name)
            if abs(got - want) > tol:
                out.append(Finding(REFUSE, (name, k_name), (get(name), k),
                                   f"expected K·{term} = {want:.4g} ± {tol:.2g}, got {got:.4g}", rate_why))
        ff_name = f"MC_{axis}RATE_FF"
        if abs(get(ff_name) - m[ff_name]) > TOLERANCE * kp_model:
            out.append(Finding(REFUSE, (ff_name,), (get(ff_name),),
                               f"expected {m[ff_name]:.4g} ± {TOLERANCE * kp_model:.2g} ({TOLERANCE:.0%} of K·P)",
                               rate_why))
        relative(f"MC_{lim}_INT_LIM", m[f"MC_{lim}_INT_LIM"], WARN,
                 "the rate integrator's limit: the torque PX4 can hold against a steady disturbance")
    for name in ("IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF"):
        relative(name, m[name], WARN, "the gyro filters' lag inside PX4's rate loop")
    if not unreadable(["MC_AIRMODE"], WARN, f"expected {m['MC_AIRMODE']:g}", "saturation handling"):
        if get("MC_AIRMODE") != m["MC_AIRMODE"]:
            out.append(Finding(WARN, ("MC_AIRMODE",), (get("MC_AIRMODE"),), f"expected {m['MC_AIRMODE']:g}",
                               "the allocator's saturation handling the companion's model assumes"))
    if output_mode == "attitude":
        att_why = "PX4's attitude loop inside the companion's position loop (attitude mode)"
        for name in [f"MC_{axis}_P" for axis, _ in AXES] + ["MC_YAW_WEIGHT"]:
            relative(name, m[name], REFUSE, att_why)
        for axis, _ in AXES:
            name = f"MC_{axis}RATE_MAX"
            want = m[name]
            if unreadable([name], REFUSE, f"expected >= {want * (1 - TOLERANCE):.4g} deg/s", att_why):
                continue
            v = get(name)
            if v < want * (1.0 - TOLERANCE):
                out.append(Finding(REFUSE, (name,), (v,), f"expected >= {want * (1 - TOLERANCE):.4g} deg/s",
                                   "PX4 clips its attitude loop's rate command there, below what the model lets through"))
            elif v > want * (1.0 + TOLERANCE):
                out.append(Finding(WARN, (name,), (v,), f"expected about {want:.4g} deg/s",
                                   "PX4 lets its attitude loop command faster rates than the model clips at"))
    return out


def allocation_effect(params: Mapping[str, float], vehicle: VehicleParams) -> np.ndarray:
    """G (4 × 4, rows and columns roll, pitch, yaw, thrust): what PX4's allocator of
    ``params``' CA_ROTORn_* makes of a unit command on this vehicle's rotors, in units of what
    the allocator of the vehicle's own geometry makes of it (the identity if they fit):
    column j is command j, row i the axis it moves."""
    true_geo = px4_rotor_geometry(vehicle)
    B_true = rotor_effectiveness([(g[0], g[1], 0.0) for g in true_geo], [g[2] for g in true_geo],
                                 [g[3] for g in true_geo])
    B_px4 = rotor_effectiveness([(params[f"CA_ROTOR{i}_PX"], params[f"CA_ROTOR{i}_PY"], 0.0) for i in range(N_ROTORS)],
                                [params[f"CA_ROTOR{i}_KM"] for i in range(N_ROTORS)],
                                [params[f"CA_ROTOR{i}_CT"] for i in range(N_ROTORS)])
    cols = [0, 1, 2, 5]                  # roll, pitch, yaw, Fz
    mix_model, _ = px4_allocation_mix(B_true)
    mix_px4, _ = px4_allocation_mix(B_px4)
    W_model = B_true[cols] @ mix_model[:, cols]
    W_px4 = B_true[cols] @ mix_px4[:, cols]
    return np.linalg.solve(W_model, W_px4)


def _allocation(params, vehicle: VehicleParams, get) -> list[Finding]:
    why = ("PX4's allocator turns the torque PX4's rate loop asks into motor commands: the companion's model "
           f"assumes the rotors of {vehicle.name} (arm {vehicle.arm_length_m:g} m, X, k_tau "
           f"{vehicle.torque_to_thrust_m:g} m)")
    out: list[Finding] = []
    for name, want in (("CA_AIRFRAME", 0.0), ("CA_ROTOR_COUNT", float(N_ROTORS))):
        v = get(name)
        if v != want:
            out.append(Finding(REFUSE, (name,), (v,), f"expected {want:g}",
                               ("not readable; " if v is None else "") + why))
    if out:
        return out
    names = [f"CA_ROTOR{i}_{k}" for i in range(N_ROTORS) for k in ("PX", "PY", "KM", "CT")]
    vals = {n: get(n) for n in names}
    if any(v is None for v in vals.values()):
        bad = [n for n in names if vals[n] is None]
        return [Finding(REFUSE, tuple(bad), tuple(None for _ in bad), "the vehicle's rotor geometry",
                        "not readable; " + why)]
    ct = [vals[f"CA_ROTOR{i}_CT"] for i in range(N_ROTORS)]
    if min(ct) <= 0.0:
        bad = [f"CA_ROTOR{i}_CT" for i in range(N_ROTORS) if ct[i] <= 0.0]
        return [Finding(REFUSE, tuple(bad), tuple(vals[n] for n in bad), "expected > 0 (equal thrust per rotor)", why)]
    try:
        G = allocation_effect(vals, vehicle)
    except np.linalg.LinAlgError:
        G = np.full((4, 4), np.nan)
    axes = ("roll", "pitch", "yaw", "thrust")
    diag_bad = [j for j in range(4) if not abs(G[j, j] - 1.0) <= TOLERANCE]
    cross_bad = [(i, j) for i in range(4) for j in range(4) if i != j and not abs(G[i, j]) <= TOLERANCE]
    if not diag_bad and not cross_bad:
        return out
    effect = [f"{axes[j]} x{G[j, j]:.2f}" for j in diag_bad]
    effect += [f"a {axes[j]} command moves {axes[i]} by {G[i, j]:+.2f}" for i, j in cross_bad]
    # which parameters to name: the positions that differ from the vehicle's (what to set),
    # KM and CT only where they differ in shape (PX4 normalises a common scale of them away)
    geo = px4_rotor_geometry(vehicle)
    a = vehicle.arm_offset_m
    km_got = [vals[f"CA_ROTOR{i}_KM"] for i in range(N_ROTORS)]
    # (their median: one odd rotor does not make the others look odd)
    km_scale = float(np.median(np.abs(km_got))) or 1.0
    ct_scale = float(np.median(ct))
    named = []
    for i, (px, py, km, _) in enumerate(geo):
        for k, want, got in (("PX", px, vals[f"CA_ROTOR{i}_PX"]), ("PY", py, vals[f"CA_ROTOR{i}_PY"])):
            if abs(got - want) > NAME_THRESHOLD * a:
                named.append(f"CA_ROTOR{i}_{k}")
        if abs(km_got[i] / km_scale - km / vehicle.torque_to_thrust_m) > NAME_THRESHOLD:
            named.append(f"CA_ROTOR{i}_KM")
        if abs(ct[i] / ct_scale - 1.0) > NAME_THRESHOLD:
            named.append(f"CA_ROTOR{i}_CT")
    named = named or names
    expected = ("the geometry of " + vehicle.name + ": " + ", ".join(
        f"rotor {i} ({g[0]:+.3f}, {g[1]:+.3f}) m KM {g[2]:+.3f}" for i, g in enumerate(geo))
        + f" (any common scale); with these PX4's allocation gives {vehicle.name} " + "; ".join(effect)
        + f" of what the model expects (fits within ±{TOLERANCE:.0%})")
    out.append(Finding(REFUSE, tuple(named), tuple(vals[n] for n in named), expected, why,
                       effect={"G": G.tolist()}))
    return out
