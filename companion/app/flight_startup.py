"""CONNECT, IDENTIFY, STREAMS: find the autopilot, know its firmware (and refuse what it cannot
fly), ask for the streams the controller needs and check what arrives.
"""

from __future__ import annotations

import asyncio
import math
import time

from .flight_defs import (
    BRIDGE_MARKERS,
    EXIT_REFUSED,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_NAMES,
    MSG_IDS,
    PARAM_INDEX_BY_NAME,
    PX4_STREAM_SOURCES,
    REQUIRED_STREAMS,
    FlightRefused,
)
from ..dds.link import is_dds_url
from ..messages import DDS_ACTUATOR_OUTPUTS
from .telemetry import firmware_from_autopilot_version


class FlightStartup:
    """CONNECT, IDENTIFY, STREAMS."""

    async def _connect(self) -> None:
        self.set_phase("CONNECT")
        t_start = time.perf_counter()
        deadline = t_start + self.cfg["link"]["heartbeat_timeout_s"]
        next_ask = t_start + 1.0
        while self.telem.heartbeat_count == 0:
            now = time.perf_counter()
            if now > deadline:
                raise FlightRefused(f"no PX4 autopilot heartbeat on {self.cfg['link']['url']} within "
                                    f"{self.cfg['link']['heartbeat_timeout_s']:g} s")
            if now > next_ask:
                # A heartbeat is 1 Hz of vehicle time; a lockstep simulator's clock may stand
                # still. Ask for one (broadcast), which PX4 answers like any requested message.
                next_ask = now + 1.0
                self.link.send(self.link.mav.command_long_encode(0, 0, MAV_CMD_REQUEST_MESSAGE, 0,
                                                                 float(MSG_IDS["HEARTBEAT"]), 0, 0, 0, 0, 0, 0))
            self.notifier.loop_alive()
            await asyncio.sleep(0.02)
        t = self.telem
        self.event("autopilot", f"PX4 autopilot: system {t.target_system}, component {t.target_component}, "
                                f"type {t.vehicle_type}, mode {t.mode_name}, {'armed' if t.armed else 'disarmed'}")
        if t.armed:
            # Before any setpoint: a companion restarted mid-flight (systemd restarts it in
            # 100 ms, well within COM_OF_LOSS_T) would otherwise keep PX4 in OFFBOARD with its
            # pre-stream's zero-thrust setpoints, or ask for OFFBOARD again over the failsafe.
            raise FlightRefused(f"the vehicle is already armed (mode {t.mode_name}): the companion takes a vehicle "
                                f"only disarmed on the ground and never grabs one in flight; the pilot or PX4 "
                                f"has it")

    async def _identify(self) -> None:
        self.set_phase("IDENTIFY")
        res = await self.command(MAV_CMD_REQUEST_MESSAGE, float(MSG_IDS["AUTOPILOT_VERSION"]))
        # the message itself may come just before or after the ACK
        for _ in range(50):
            if self.telem.autopilot_version is not None:
                break
            await asyncio.sleep(0.01)
        if self.telem.autopilot_version is None:
            raise FlightRefused(f"the autopilot did not send AUTOPILOT_VERSION "
                                f"(REQUEST_MESSAGE result {MAV_RESULT_NAMES.get(res, res)})")
        self.firmware = firmware_from_autopilot_version(self.telem.autopilot_version, BRIDGE_MARKERS)
        self.event("firmware", self.firmware.text, capabilities=self.firmware.capabilities)
        sync = self.cfg["loop"]["sync_inputs"]
        if sync == "on" or (sync == "auto" and self.firmware.is_hil_bridge):
            # Streams at least as fast as ATTITUDE must be of the attitude's instant before a
            # cycle runs; slower ones are used as they are.
            att_rate = self.cfg["streams"]["ATTITUDE"] or self.cfg["loop"]["rate_hz"]
            self._sync_imu = self.cfg["streams"]["HIGHRES_IMU"] >= att_rate
            self._sync_pos = self.cfg["streams"]["LOCAL_POSITION_NED"] >= att_rate
            if self.firmware.lockstep:
                # A lockstep bridge sends the whole instant in one burst and its time waits
                # for our answer: wait for all of it (up to the input-age limit, where the
                # safety layer takes over) rather than fly on a partial instant after a
                # stall of this machine, which would make the flight differ from run to run.
                self._sync_grace_s = max(self._sync_grace_s, self.cfg["safety"]["input_max_age_s"])
        if self.firmware.lockstep:
            # Its time waits for our answer, so we cannot fall behind it, and which of an
            # instant's datagrams had come in when a drain read the socket depends on timing:
            # with the drain the same lockstep flight differed (3 of 5 runs of
            # test_the_same_lockstep_flight_twice_is_the_same_to_the_bit). One datagram per
            # loop iteration there, as before; the drain is for autopilots that do not wait.
            self.link.drain = False
        fl = self.cfg["flight"]
        # (a mission's own take-off is its vertical climb: no lift first, flight_mission.py)
        if fl["takeoff"] == "climb" or (fl["takeoff"] == "auto"
                                        and not getattr(self.base_trajectory, "vertical_takeoff", False)):
            self._takeoff_lift_m = fl["takeoff_height_m"]
        ld = self.cfg["flight"]["land_detector"]
        has_detector = getattr(self.link, "has_land_detector", True)
        if ld == "autopilot" and not has_detector:
            raise FlightRefused("flight.land_detector is autopilot, but this link carries no land detector (PX4 "
                                "v1.15 does not publish vehicle_land_detected over uXRCE-DDS): use auto or heuristic")
        self._use_autopilot_landed = ld == "autopilot" or (ld == "auto" and has_detector
                                                            and not self.firmware.is_hil_bridge)
        dds = is_dds_url(self.cfg["link"]["url"])
        if self.output in DDS_ACTUATOR_OUTPUTS:
            if not dds:
                raise FlightRefused(f"output mode {self.output!r} is PX4's uXRCE-DDS path (PX4 >= 1.14 takes no "
                                    f"actuator setpoints over MAVLink): fly it on a dds:// link, or use rates or "
                                    f"attitude over MAVLink")
            self.link.configure_actuators(self.output, self._vehicle())
            gains = getattr(getattr(self.controller, "gains", None), "name", "?")
            self.event("output", f"{self.output} over uXRCE-DDS, gains {gains} ({self.link!r})", gains=gains)
        elif self.output == "actuators" and dds:
            raise FlightRefused("output mode 'actuators' is SET_ACTUATOR_CONTROL_TARGET over MAVLink; over a dds:// "
                                "link fly thrust_torque (PX4's allocator) or motors")
        if self.output == "actuators":
            ok, why = self.firmware.accepts_actuator_setpoints()
            if not ok:
                raise FlightRefused(f"output mode 'actuators' refused: {why}")
            self.event("output", why)
        if not self.firmware.capabilities & 64 and self.output in ("attitude", "rates"):
            self.event("warning", "autopilot does not advertise SET_ATTITUDE_TARGET; trying anyway")

    async def _read_param(self, name: str) -> float | None:
        """One PX4 parameter by name (PARAM_REQUEST_READ); None if there is no answer (PX4 does
        not answer an unknown name)."""
        lc = self.cfg["link"]
        for _ in range(lc["command_retries"] + 1):
            self.telem.params.pop(name, None)
            self.link.send(self.link.mav.param_request_read_encode(
                self.telem.target_system, self.telem.target_component, name.encode("ascii"),
                PARAM_INDEX_BY_NAME))
            fut = self._loop.create_future()
            self._param_waiters[name] = fut
            try:
                return await asyncio.wait_for(fut, lc["command_timeout_s"])
            except asyncio.TimeoutError:
                continue
            finally:
                self._param_waiters.pop(name, None)
        return None

    async def _read_params(self, names, window: int = 8) -> dict[str, float | None]:
        """Several PX4 parameters by name, ``window`` requests in flight at a time (a serial
        link's TX budget is shared with the streams); None for those never answered."""
        names = list(dict.fromkeys(names))
        out: dict[str, float | None] = {}
        sem = asyncio.Semaphore(window)

        async def one(name: str) -> None:
            async with sem:
                out[name] = await self._read_param(name)

        await asyncio.gather(*(one(n) for n in names))
        return {n: out[n] for n in names}

    def _vehicle(self):
        """The vehicle the companion's model is of."""
        from ..vehicle import load_vehicle

        return self.vehicle_params if self.vehicle_params is not None else load_vehicle(self.cfg["controller"]["vehicle"])

    async def _check_autopilot_params(self) -> None:
        """Before anything streams or arms: do PX4's parameters fit the vehicle the companion's
        model is of (companion.autopilot_fit)? Refused (exit 4) with the misfits named, unless
        safety.autopilot_params is accept (--accept-autopilot-params): then flown, each one a
        warning."""
        from ..autopilot_fit import REFUSE, check_autopilot_params, params_needed

        vehicle = self._vehicle()
        limits = getattr(getattr(self.controller, "gains", None), "limits", None)
        tilt = limits.get("tilt_max_deg") if isinstance(limits, dict) else None
        names = params_needed(self.output)
        if not getattr(self.link, "can_read_params", True):
            why = (f"PX4's parameters cannot be read on {self.cfg['link']['url']} (PX4 v1.15 has no parameter "
                   f"service over uXRCE-DDS)")
            if self.cfg["safety"]["autopilot_params"] == "accept":
                self.event("warning", f"{why}: {len(names)} parameters not checked against {vehicle.name} "
                                      f"(safety.autopilot_params: accept)")
                return
            raise FlightRefused(f"{why}, so the companion cannot check that PX4 is set up for {vehicle.name}. "
                                f"Give the link PX4's MAVLink as a side link for the check "
                                f"(dds://?mavlink=udpin://0.0.0.0:14540), or fly unchecked: "
                                f"--accept-autopilot-params (safety.autopilot_params: accept)")
        values = await self._read_params(names)
        findings = check_autopilot_params(values, vehicle, self.output, tilt)
        refused = [f for f in findings if f.action == REFUSE]
        for f in findings:
            if f.action != REFUSE:
                self.event("warning", f"PX4 parameter: {f.text()}")
        if not refused:
            self.event("autopilot_params", f"PX4's parameters fit {vehicle.name} ({len(names)} read, "
                                           f"{len(findings)} warning(s))", values=values)
            return
        what = "; ".join(f.text() for f in refused)
        names_bad = sorted({n for f in refused for n in f.names})
        if self.cfg["safety"]["autopilot_params"] == "accept":
            self.event("warning", f"PX4's parameters do not fit {vehicle.name}, flown anyway "
                                  f"(safety.autopilot_params: accept): {what}", misfits=names_bad, values=values)
            return
        self.event("autopilot_params", f"{len(names_bad)} PX4 parameter(s) do not fit {vehicle.name}",
                   misfits=names_bad, values=values)
        raise FlightRefused(
            f"PX4's parameters do not fit the vehicle this companion is configured for ({vehicle.name}): "
            f"{', '.join(names_bad)}. {what}. Load the vehicle's parameters into PX4 (the F450's: "
            f"`companion params push firmware_params/px4_sitl_f450.params --link URL` on PX4 SITL, the "
            f"firmware_params/px4_pixhawk6x_f450_*.params files on a Pixhawk 6X), or configure the companion "
            f"for the vehicle PX4 flies (controller.vehicle); to fly anyway: --accept-autopilot-params "
            f"(safety.autopilot_params: accept)")

    async def _stream_ceilings(self) -> None:
        """How fast each control stream's source updates on this autopilot: PX4's parameters;
        the HIL bridge gives what is asked (its streams are timed by its own clock)."""
        for name in REQUIRED_STREAMS:
            self.stream_ceilings_hz[name] = math.inf
        if self.firmware is None or self.firmware.is_hil_bridge:
            return
        values: dict[str, float | None] = {}
        for name, (param, to_hz, text) in PX4_STREAM_SOURCES.items():
            if param not in values:
                values[param] = await self._read_param(param)
            v = values[param]
            if v is None or not math.isfinite(v) or v <= 0:
                self.event("warning", f"{param} not readable: the {name} rate is checked against the "
                                      f"asked rate only")
                continue
            self.stream_ceilings_hz[name] = float(to_hz(v))
            self._stream_ceiling_why[name] = text.format(v)
        self.event("streams", "sources on the autopilot: " + ", ".join(
            f"{k} <= {v:.0f} Hz ({self._stream_ceiling_why[k]})" for k, v in self.stream_ceilings_hz.items()
            if math.isfinite(v)), ceilings_hz=self.stream_ceilings_hz)

    async def _request_streams(self) -> None:
        self.set_phase("STREAMS")
        await self._stream_ceilings()
        for name, hz in self.cfg["streams"].items():
            if hz <= 0:
                continue
            res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, float(MSG_IDS[name]), 1e6 / hz)
            if res != MAV_RESULT_ACCEPTED:
                msg = f"SET_MESSAGE_INTERVAL {name} {hz:g} Hz: {MAV_RESULT_NAMES.get(res, 'no answer')}"
                if name in REQUIRED_STREAMS:
                    raise FlightRefused(msg)
                self.event("warning", msg)

    def stream_expectation(self, name: str) -> tuple[float, float, str]:
        """For a control stream: the rate the controller needs (loop.stream_min_hz: slower is
        refused), the rate it should reach on a healthy link ((1 − stream_rate_tolerance) ×
        the asked rate capped by its source's update rate on the autopilot: slower is a
        warning), and what was asked of whom, for the messages."""
        lc = self.cfg["loop"]
        asked = self.cfg["streams"][name]
        ceiling = self.stream_ceilings_hz.get(name, math.inf)
        expect = min(asked if asked > 0 else math.inf, ceiling)
        healthy = (1.0 - lc["stream_rate_tolerance"]) * expect if math.isfinite(expect) else 0.0
        src = (f", its source gives <= {ceiling:.0f} Hz ({self._stream_ceiling_why[name]})"
               if ceiling < (asked if asked > 0 else math.inf) else "")
        return lc["stream_min_hz"][name], healthy, f"asked {asked:g} Hz{src}"

    def _verify_streams(self) -> None:
        """A stream slower than the controller needs is refused (exit 4); one slower than a
        healthy link would give is flown with a warning: PX4 over a serial link shares its
        TX budget (baud/20 B/s) among its streams and sends them slower than asked, by design."""
        window = self.cfg["loop"]["stream_check_s"]
        problems, slow = [], []
        for name, s in (("ATTITUDE", self.telem.attitude), ("HIGHRES_IMU", self.telem.imu),
                        ("LOCAL_POSITION_NED", self.telem.position)):
            rate = self.telem.rate_hz(s, window)
            self.stream_rates[name] = rate
            floor, healthy, asked = self.stream_expectation(name)
            if rate < floor:
                problems.append(f"{name} arrives at {rate:.0f} Hz ({asked}); the controller needs >= "
                                f"{floor:g} Hz (loop.stream_min_hz)")
            elif rate < healthy:
                slow.append(f"{name} arrives at {rate:.0f} Hz ({asked}; a healthy link gives >= "
                            f"{healthy:.0f} Hz): a link budget or losses; flying, the controller needs "
                            f">= {floor:g} Hz")
        self.event("streams", ", ".join(f"{k} {v:.0f} Hz" for k, v in self.stream_rates.items()),
                   rates=self.stream_rates)
        if problems:
            raise FlightRefused("streams too slow (vehicle time): " + "; ".join(problems))
        for w in slow:
            self.event("warning", w)

    def _refuse(self, why: str) -> None:
        self.end_reason = why
        self.exit_code = EXIT_REFUSED
        self.event("refused", why)
        self.set_phase("DONE")

    def _last_statustext(self) -> str:
        return f"({self.telem.statustexts[-1]})" if self.telem.statustexts else ""
