"""The companion's figures: cost per cycle and of each part, the whole cycle over UDP loopback,
simulation speed, MAVSDK's cost of one set_attitude call, loop latency and rate against the
real-time bridge, memory. Every figure is printed with the machine it ran on (CPU, cores, load
average); results and commands in docs/performance.md.

    ip netns exec NS .venv/bin/python benchmarks/companion_cycle.py [--output rates|attitude|actuators]
        [--cycles 5000] [--repeats 3] [--mavsdk auto|px4|bridge|none] [--seconds 60]
        [--rate 1000 --trigger timer] [--rt] [--skip-costs] [--skip-sim-speed] [--skip-realtime]

(it opens UDP ports and, with --mavsdk px4, starts PX4 SITL: run it in a network namespace of
its own.)

1. Cost per cycle, in-process, no sockets: the MAVLink frames of each control instant of a
   simulated Case C flight (ATTITUDE, HIGHRES_IMU, LOCAL_POSITION_NED, as the bridge packs
   them) → decode (the link's: companion.link.parse_frames, the three as TelemetryFrame into
   Telemetry.handle_frame, as the flight's link delivers them) → Telemetry → Measurement →
   controller (observer inside) → safety checks → setpoint packed. Each part timed on its own
   (decode, observer step, controller without the observer, encode with the project's packer)
   and, for comparison, pymavlink's parser and message object for the same frames, and
   "observer + controller + encode" (issue 13's target, < 25 µs median), for the compiled
   controller (the default) and the interpreted one, both with the observer's compiled
   kernels, in interleaved passes. Then the same cycle
   with real sockets: a peer sends each instant in one datagram to the companion side, which
   decodes → observes → controls → encodes → sends the setpoint back (its cycle, and the
   peer's round trip).
2. Single-vehicle simulated seconds per wall second (benchmarks/sim_speed.py).
3. MAVSDK (the installed 4.x, its C++ core) ``offboard.set_attitude``: the cost of one call
   against PX4 SITL (SIH, started here) or the bridge, and our whole cycle against it as a
   ratio, from the same run.
4. Loop latency and sustained rate on loopback: `sim-bridge run` (real time, 1 kHz physics,
   the control streams at --rate, asked with SET_MESSAGE_INTERVAL) and `companion fly --rate R
   --trigger T` as two processes over UDP 127.0.0.1. The bridge stamps each ATTITUDE it sends
   armed in OFFBOARD and the setpoint that answers it (same time_boot_ms) when it arrives:
   latency median/p99/max; a miss is an ATTITUDE not answered within one control period of
   the bridge (4 ms). The figures are the bridge's own (its JSON summary,
   "setpoint_latency") and the companion's summary (cycle, arrival → send, loop rate). A
   third, idle process (sleeps 1 ms at a time) reports the machine-wide stalls of the same
   run, so a late answer can be told from a machine that stopped everyone. The companion's
   resident memory in flight (VmRSS until touchdown) and VmHWM, and whether torch got imported.

Targets: issue 13, observer + controller + encode < 25 µs median, 1 kHz held; issue 5, cycle
p99 <= 500 us, latency p99 <= 2 ms, 250 Hz for 60 s with < 0.1 % misses, RSS <= 200 MB.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_util import cpu_model  # noqa: E402


def _machine() -> str:
    """CPU model, cores, load average, versions: printed beside every figure."""
    import platform

    model = cpu_model()
    la = os.getloadavg()
    try:
        import numba
        nb = numba.__version__
    except ImportError:
        nb = "absent"
    return (f"{model}, {os.cpu_count()} CPUs, load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}; Python "
            f"{platform.python_version()}, numpy {np.__version__}, numba {nb}")


def _recorded_frames(controller_name: str, output: str, cycles: int):
    """The MAVLink frames of each control instant of a simulated Case C flight (ATTITUDE,
    HIGHRES_IMU, LOCAL_POSITION_NED, as the bridge packs them), and its trajectory."""
    from pymavlink.dialects.v20 import common as mavlink2

    from companion.control.registry import make_controller
    from companion.vehicle import load_vehicle
    from sim_bridge.runner import run_closed_loop
    from sim_bridge.scenario import load_scenario

    vehicle = load_vehicle("f450")
    sc = load_scenario("case_c").with_duration(max(4.0, cycles / 250.0))
    log = run_closed_loop(sc, make_controller(controller_name, vehicle, None, output))
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = []
    for k in range(len(log)):
        t = float(log["t"][k])
        tb = round(t * 1000)
        e, g, p, v = log["meas_euler"][k], log["meas_gyro"][k], log["meas_pos"][k], log["meas_vel"][k]
        buf = tx.attitude_encode(tb, *e, *g).pack(tx)
        buf += tx.highres_imu_encode(round(t * 1e6), 0.0, 0.0, -9.81, *g, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0,
                                     20.0, 0x1FFF).pack(tx)
        buf += tx.local_position_ned_encode(tb, *p, *v).pack(tx)
        frames.append((t, bytes(buf)))
    hb = tx.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(tx)
    return vehicle, sc.make_trajectory(), frames[:cycles], hb


class _Cycle:
    """The flight process's cycle on one instant's frames, its parts timed separately:
    decode (the link's parse_frames + Telemetry) → Measurement → reference → safety → controller
    (the observer inside, timed on its own) → safety → setpoint packed. ``backend``: the
    label in BACKENDS (the observer's and the controller's backend)."""

    def __init__(self, controller_name: str, output: str, backend: str, vehicle, traj, hb):
        from pymavlink.dialects.v20 import common as mavlink2

        from companion.app.safety import SafetyMonitor
        from companion.app.settings import load_settings
        from companion.app.telemetry import FRAME_MESSAGES, Telemetry
        from companion.control.registry import make_controller
        from companion.link import TelemetryFrame, hot_ids, parse_frames

        _, kernels = BACKENDS[backend]
        before = os.environ.get("COMPANION_KERNELS")
        os.environ["COMPANION_KERNELS"] = kernels     # companion.jit: the observer's and the controller's
        try:
            self.ctrl = make_controller(controller_name, vehicle, None, output)
        finally:
            if before is None:
                del os.environ["COMPANION_KERNELS"]
            else:
                os.environ["COMPANION_KERNELS"] = before
        self.traj = traj
        from companion.app.setpoints import encode_setpoint, pack_setpoint
        # (imported here: an import statement in run() cost ~1 us of each cycle's figure)
        self.encode_setpoint, self.pack_setpoint = encode_setpoint, pack_setpoint
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        # the link's receive path as the flight sets it up (MavlinkLink._feed, set_telemetry_handler):
        # ATTITUDE, HIGHRES_IMU, LOCAL_POSITION_NED as TelemetryFrame to Telemetry.handle_frame
        self.parse_frames = parse_frames
        self.frame_ids = hot_ids(FRAME_MESSAGES)
        self.TelemetryFrame = TelemetryFrame
        self.out = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.telem = Telemetry(1)
        # for comparison only: pymavlink's parser, into a Telemetry of its own
        self.rx_pymavlink = mavlink2.MAVLink(None)
        self.rx_pymavlink.robust_parsing = True
        self.telem_pymavlink = Telemetry(1)
        self.safety = SafetyMonitor(load_settings()["safety"])
        for m in self.rx.parse_buffer(hb):
            self.telem.handle(m, 0.0)
            self.telem_pymavlink.handle(m, 0.0)
        self.first = True
        self.obs_ns = 0
        obs = getattr(self.ctrl, "observer", None)
        if obs is not None:
            upd = obs.update
            clock = time.perf_counter_ns

            def timed(*a, **k):
                t0 = clock()
                r = upd(*a, **k)
                self.obs_ns += clock() - t0
                return r
            obs.update = timed

    def run(self, buf: bytes, t0_ns: int | None = None, send=None) -> tuple[int, ...]:
        """One cycle on ``buf``, from ``t0_ns`` (the datagram's arrival) or from now."""
        encode_setpoint, pack_setpoint = self.encode_setpoint, self.pack_setpoint
        clock = time.perf_counter_ns
        cpu = time.thread_time_ns
        c0 = cpu()
        if t0_ns is None:
            # the cycle starts after the thread-CPU probe (a ~1 us system call the flight does not make)
            t0_ns = clock()
        telem = self.telem
        now = t0_ns * 1e-9
        for m in self.parse_frames(self.rx, buf, self.frame_ids):
            if type(m) is self.TelemetryFrame:
                telem.handle_frame(m, now)
            else:
                telem.handle(m, now)
        t1 = clock()
        meas = telem.measurement()
        if self.first:
            self.ctrl.reset(meas)
            self.first = False
        ref = self.traj.sample(meas.t_s)
        self.safety.check_inputs(0.0, "attitude")
        self.safety.check_measurement(meas)
        self.obs_ns = 0
        c2 = cpu()
        t2 = clock()
        res = self.ctrl.update(meas, ref)
        t3 = clock()
        self.safety.check_output(res, meas.t_s)
        t4 = clock()
        sp = res.setpoint
        tb = round(meas.t_s * 1000)
        out = self.out
        frame = pack_setpoint(out, sp, tb, 1, 1)
        out.seq = (out.seq + 1) % 256
        if send is not None:
            send(frame)
        t5 = clock()
        c5 = cpu()
        # for comparison only: pymavlink's message object, encode + pack
        encode_setpoint(out, sp, tb, 1, 1).pack(out)
        t6 = clock()
        # for comparison only: the same frames through pymavlink's parser
        for m in self.rx_pymavlink.parse_buffer(buf):
            self.telem_pymavlink.handle(m, now)
        t7 = clock()
        return (t1 - t0_ns, self.obs_ns, (t3 - t2) - self.obs_ns, t5 - t4, t6 - t5, t5 - t0_ns, c5 - c2, c5 - c0,
                t7 - t6)


#: label → (observer, controller) kernels: compiled (what flies). The same source interpreted
#: ($COMPANION_KERNELS=interpreted, companion.jit) is for debugging, not timed here.
BACKENDS = {"compiled": ("compiled", "compiled")}

COST_NAMES = ("decode", "observer", "controller", "encode", "encode_pymavlink", "cycle", "obs_ctrl_enc_cpu",
              "cycle_cpu", "decode_pymavlink")


def cycle_costs(controller_name: str, output: str, cycles: int, repeats: int) -> dict:
    """Each part's cost per cycle over ``repeats`` passes of the recorded flight, for each of
    BACKENDS (interleaved passes, so all see the same load)."""
    vehicle, traj, frames, hb = _recorded_frames(controller_name, output, cycles)
    res: dict = {}
    for rep in range(repeats):
        for backend in BACKENDS:
            cyc = _Cycle(controller_name, output, backend, vehicle, traj, hb)
            rows = [cyc.run(buf) for _, buf in frames]
            a = np.array(rows[50:], dtype=float) / 1000.0       # µs; the first 50 warm up
            d = res.setdefault(backend, {k: [] for k in COST_NAMES + ("obs_ctrl_enc",)})
            for i, k in enumerate(COST_NAMES):
                d[k].append(a[:, i])
            d["obs_ctrl_enc"].append(a[:, 1] + a[:, 2] + a[:, 3])
    return res


def udp_cycle(controller_name: str, output: str, cycles: int) -> dict:
    """The whole cycle with real sockets on loopback: a peer sends each instant's frames in one
    datagram; the companion side receives it, decodes, estimates, controls, packs and sends the
    setpoint back; the peer receives it. Cycle: datagram in hand → setpoint sent (the flight
    process's own figure); round trip: the peer's send → the peer's receive of the answer."""
    import socket

    vehicle, traj, frames, hb = _recorded_frames(controller_name, output, cycles)
    cyc = _Cycle(controller_name, output, "compiled", vehicle, traj, hb)
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    comp.bind(("127.0.0.1", 0))
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    comp_addr, peer_addr = comp.getsockname(), peer.getsockname()
    clock = time.perf_counter_ns
    cycle, rtt = [], []
    try:
        for _, buf in frames:
            t0 = clock()
            peer.sendto(buf, comp_addr)
            data = comp.recv(2048)
            t1 = clock()
            r = cyc.run(data, t1, lambda f: comp.sendto(f, peer_addr))
            peer.recv(2048)
            t2 = clock()
            cycle.append(r[5])
            rtt.append(t2 - t0)
    finally:
        comp.close()
        peer.close()
    return {"cycle": np.array(cycle[50:]) / 1000.0, "rtt": np.array(rtt[50:]) / 1000.0}


def sim_speed() -> str:
    """benchmarks/sim_speed.py's figures (one vehicle, in-process), as it prints them."""
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "sim_speed.py"), "--duration", "10",
                        "--repeat", "2"], cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    return (r.stdout.strip() or r.stderr.strip()[-500:])


def mavsdk_set_attitude(target: str, calls: int) -> dict:
    """MAVSDK's cost of one ``offboard.set_attitude`` call (its C++ core through the Python
    binding), against real PX4 SITL (``target`` px4) or the bridge (``bridge``): median, p99 µs."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.offboard.offboard import Attitude, Offboard

    port = _free_port() if target == "bridge" else 14540
    proc = px4 = None
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{port}" if target == "bridge" else "udpin://0.0.0.0:14540")
    try:
        if target == "px4":
            from sim_bridge.px4_sitl import Px4Sitl
            px4 = Px4Sitl("sih").start()
        else:
            proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover",
                                     "--link", f"udpout://127.0.0.1:{port}", "--status-interval", "3600"],
                                    cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        system = sdk.first_autopilot(60.0)
        if system is None:
            return {"error": f"MAVSDK found no autopilot ({target})"}
        offboard = Offboard(system)
        clock = time.perf_counter_ns
        out = []
        for i in range(calls):
            att = Attitude(0.1 * (i % 10), 0.0, 0.0, 0.0)     # disarmed: PX4 ignores it, MAVSDK sends it
            t0 = clock()
            offboard.set_attitude(att)
            out.append(clock() - t0)
            time.sleep(0.001)
        a = np.array(out[100:]) / 1000.0
        return {"target": target, "calls": int(a.size), "median_us": float(np.median(a)),
                "p99_us": float(np.percentile(a, 99)), "sample": a}
    finally:
        del sdk
        if px4 is not None:
            px4.stop()
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_kb(pid: int) -> tuple[int, int]:
    try:
        txt = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0, 0
    vals = {line.split(":")[0]: int(line.split()[1]) for line in txt.splitlines() if line.startswith(("VmRSS", "VmHWM"))}
    return vals.get("VmRSS", 0), vals.get("VmHWM", 0)


def _maps_mention(pid: int, word: str) -> bool:
    try:
        return word in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _fifo(priority: int) -> None:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


# A third process that only sleeps 1 ms at a time and notes when it overslept by > 10 ms: a
# stall it sees at the same instant as the bridge and the companion is machine-wide (the OS or
# the hypervisor gave the CPUs to someone else), not something either process did.
_STALL_MONITOR = r"""
import gc, json, sys, time
gc.disable()
ev = []
last = time.perf_counter()
try:
    while True:
        time.sleep(0.001)
        now = time.perf_counter()
        if now - last > 0.010:
            ev.append(round((now - last) * 1e3, 1))
        last = now
except KeyboardInterrupt:
    pass
print(json.dumps(ev), flush=True)
"""


def realtime_loop(controller_name: str, output: str, seconds: float, rt: bool = False, rate_hz: float = 250.0,
                  trigger: str = "attitude") -> dict:
    import yaml

    port = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="companion_bench_"))
    # If the OS starves a process for > 100 ms the companion (rightly) hands over to PX4 hold.
    # For a 60 s rate figure the age limit is relaxed to 2 s, so such stalls show up as
    # latency and misses instead of ending the flight.
    cfg = yaml.safe_load((ROOT / "configs" / "companion.yaml").read_text())
    cfg["safety"]["input_max_age_s"] = 2.0
    # the control streams at the loop's rate (SET_MESSAGE_INTERVAL; the bridge gives what is asked)
    for name in ("ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED"):
        cfg["streams"][name] = float(rate_hz)
    if os.environ.get("BENCH_NO_TLOG"):
        cfg["link"]["tlog"] = False
    cfg_path = tmp / "bench_companion.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    scenario = "hover"
    if rate_hz != 250.0:
        # the bridge streams and runs its emulated PX4 at the scenario's control rate (250 Hz in
        # hover.yaml): the same scenario at the companion's rate (1 kHz physics: a whole ratio)
        sc = yaml.safe_load((ROOT / "configs" / "scenarios" / "hover.yaml").read_text())
        sc["control_rate_hz"] = float(rate_hz)
        sc["name"] = f"hover_{rate_hz:g}hz"
        (tmp / "hover_rate.yaml").write_text(yaml.safe_dump(sc))
        scenario = str(tmp / "hover_rate.yaml")
    bridge_cmd = [sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", scenario,
                  "--link", f"udpout://127.0.0.1:{port}", "--status-interval", "3600"]
    comp_cmd = [sys.executable, "-m", "companion.cli", "fly", "--config", str(cfg_path),
                "--link", f"udpin://127.0.0.1:{port}", "--scenario", scenario, "--duration", str(seconds),
                "--controller", controller_name, "--output", output, "--log", str(tmp), "--no-plots", "--quiet",
                "--rate", str(rate_hz), "--trigger", trigger]
    # as deployed (systemd/companion.service: SCHED_FIFO 20); the bridge, standing in for the
    # autopilot's own processor, gets FIFO 10
    mon = subprocess.Popen([sys.executable, "-c", _STALL_MONITOR], stdout=subprocess.PIPE, text=True)
    comp = subprocess.Popen(comp_cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: _fifo(20)) if rt else None)
    bridge = subprocess.Popen(bridge_cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              preexec_fn=(lambda: _fifo(10)) if rt else None)
    rss = []                  # (VmRSS, VmHWM, before touchdown) kB
    landed = False
    torch_mapped = False
    err = ""
    try:
        while comp.poll() is None:
            try:
                comp.wait(1.0)
            except subprocess.TimeoutExpired:
                pass
            r = _rss_kb(comp.pid)
            if r[0]:
                if not landed:
                    try:
                        landed = '"new_phase": "LANDED"' in (tmp / "events.jsonl").read_text()
                    except OSError:
                        pass
                rss.append(r + (not landed,))
                torch_mapped = torch_mapped or _maps_mention(comp.pid, "libtorch")
        err = comp.stderr.read()
    finally:
        if comp.poll() is None:
            comp.kill()
        if bridge.poll() is None:
            bridge.send_signal(signal.SIGINT)     # by PID: the bridge prints its summary and exits
        try:
            bout, berr = bridge.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            bridge.kill()
            bout, berr = bridge.communicate()
        if mon.poll() is None:
            mon.send_signal(signal.SIGINT)    # by PID: it prints what it saw and exits
    try:
        stalls = json.loads(mon.communicate(timeout=10)[0] or "[]")
    except (subprocess.TimeoutExpired, ValueError):
        mon.kill()
        stalls = []
    bsum = {}
    for line in bout.splitlines():
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("event") == "summary":
            bsum = d
    (tmp / "bridge_summary.json").write_text(json.dumps(bsum, indent=1))
    summary = json.loads((tmp / "summary.json").read_text()) if (tmp / "summary.json").exists() else {}
    loop = summary.get("loop", {})
    lat = bsum.get("setpoint_latency") or {}
    tick = bsum.get("tick_lateness_ms") or {}
    att = lat.get("attitudes", 0)
    ot = lat.get("on_time") or {}
    f = (lambda v: float("nan") if v is None else v)
    lines = [
        f"loop on loopback (bridge sends ATTITUDE -> bridge receives the setpoint; sim-bridge run, real time, "
        f"1 kHz physics, {rate_hz:g} Hz streams and control period), {att} ATTITUDEs sent armed in OFFBOARD over {f(bsum.get('wall_time_s')):.1f} s "
        f"of bridge wall time: latency median {f(lat.get('median_ms')):.2f} ms, p99 {f(lat.get('p99_ms')):.2f} ms, "
        f"max {f(lat.get('max_ms')):.2f} ms (target p99 <= 2 ms)",
        f"misses (ATTITUDE not answered within {f(lat.get('period_ms')):.0f} ms): {lat.get('misses')} = "
        f"{f(lat.get('miss_percent')):.3f} % (target < 0.1 %); answered {lat.get('answered')}; over the "
        f"{ot.get('attitudes')} the bridge sent on time (not catching up after a stall of its own): "
        f"{ot.get('misses')} = {f(ot.get('miss_percent')):.3f} %",
        f"bridge: {f(bsum.get('control_periods_per_s')):.1f} control periods per wall second, tick lateness p99 "
        f"{f(tick.get('p99')):.2f} ms, max {f(tick.get('max')):.2f} ms, resyncs {bsum.get('resyncs')}",
        f"companion side: cycle p99 {f(loop.get('cycle_us_p99')):.0f} us, arrival -> send p99 "
        f"{f(loop.get('latency_us_p99')):.0f} us, loop {f(loop.get('loop_rate_hz')):.1f} Hz, "
        f"watchdog timeouts {loop.get('watchdog_timeouts')}, exit {summary.get('exit_code')} "
        f"({summary.get('end_reason')})",
        f"machine stalls seen by an idle third process over the run: {len(stalls)} over 10 ms, "
        f"{sum(1 for x in stalls if x > 50)} over 50 ms, max {max(stalls, default=0.0):.0f} ms, "
        f"{sum(stalls):.0f} ms in all",
        f"companion RSS in flight: {max([r for r, _, fl in rss if fl] or [0]) / 1024:.0f} MB; whole process "
        f"incl. the end-of-flight metrics: VmHWM {max(h for _, h, _ in rss) / 1024:.0f} MB "
        f"(target <= 200 MB); libtorch mapped: {torch_mapped}" if rss else "companion RSS: not measured",
        f"logs: {tmp} (bridge_summary.json, summary.json)",
    ]
    if summary.get("exit_code") not in (0, None):
        lines.append("companion stderr: " + err[-800:])
    if not bsum:
        lines.append("bridge stderr: " + berr[-800:])
    return {"lines": lines}


def _fmt(a) -> str:
    return f"median {np.median(a):7.1f} us, p99 {np.percentile(a, 99):7.1f} us"


def _fmt_runs(runs: list) -> str:
    """Median and p99 over all passes, and the spread of the passes' medians."""
    allv = np.concatenate(runs)
    meds = [float(np.median(r)) for r in runs]
    return f"{_fmt(allv)}  (pass medians {min(meds):.1f}-{max(meds):.1f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", default="ndi_ftsmc")
    ap.add_argument("--output", default="rates", choices=("attitude", "rates", "actuators"),
                    help="setpoint kind (default rates, as configs/companion.yaml flies)")
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3, help="passes over the recorded flight per observer")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=250.0, help="companion fly --rate and the streams' rate (Hz)")
    ap.add_argument("--trigger", default="attitude", choices=("attitude", "timer"))
    ap.add_argument("--mavsdk", default="auto", choices=("auto", "px4", "bridge", "none"),
                    help="measure MAVSDK's offboard.set_attitude against PX4 SITL (auto: if its launcher "
                         "is found) or the bridge")
    ap.add_argument("--mavsdk-calls", type=int, default=3000)
    ap.add_argument("--skip-costs", action="store_true")
    ap.add_argument("--skip-sim-speed", action="store_true")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--rt", action="store_true",
                    help="run the companion SCHED_FIFO 20 as systemd/companion.service does (needs the right)")
    args = ap.parse_args()
    print(f"machine: {_machine()}")
    ours = None
    if not args.skip_costs:
        c = cycle_costs(args.controller, args.output, args.cycles, args.repeats)
        print(f"cost per cycle, in-process ({args.controller}, {args.output}, Case C flight, "
              f"{args.cycles - 50} cycles x {args.repeats} passes per backend):")
        labels = {"decode": "decode (link.parse_frames + Telemetry)",
                  "decode_pymavlink": "decode (pymavlink parse + Telemetry)", "observer": "observer step",
                  "controller": "controller (NDI-FTSMC, PX4 model) w/o observer",
                  "encode": "encode (SET_ATTITUDE_TARGET packer)", "encode_pymavlink": "encode (pymavlink encode+pack)",
                  "obs_ctrl_enc": "observer + controller + encode",
                  "obs_ctrl_enc_cpu": "... the same, thread CPU time (+ safety check)",
                  "cycle": "cycle: decode -> ... -> encode", "cycle_cpu": "... the same, thread CPU time"}
        for backend, (ob, cb) in BACKENDS.items():
            print(f"  {backend} (observer {ob}, controller {cb}):")
            for k, label in labels.items():
                print(f"    {label:48s} {_fmt_runs(c[backend][k])}")
        u = udp_cycle(args.controller, args.output, args.cycles)
        ours = u["cycle"]
        print(f"whole cycle over UDP loopback (compiled controller and observer; decode -> observer -> controller -> encode -> send), "
              f"{u['cycle'].size} cycles: {_fmt(u['cycle'])}; peer's round trip {_fmt(u['rtt'])}")
        print(f"machine after the costs: {_machine()}")
    if not args.skip_sim_speed:
        print("single-vehicle simulation speed (benchmarks/sim_speed.py --duration 10 --repeat 2):")
        for line in sim_speed().splitlines():
            print("  " + line)
    target = args.mavsdk
    if target == "auto":
        from sim_bridge.px4_sitl import skip_reason
        target = "px4" if skip_reason() is None else "bridge"
    if target != "none":
        try:
            m = mavsdk_set_attitude(target, args.mavsdk_calls)
        except Exception as exc:   # noqa: BLE001 - a benchmark reports what failed and goes on
            m = {"error": f"{type(exc).__name__}: {exc}"}
        if "error" in m:
            print(f"MAVSDK offboard.set_attitude: not measured ({m['error']})")
        else:
            print(f"MAVSDK {_mavsdk_version()} offboard.set_attitude against "
                  f"{'PX4 SITL (SIH)' if target == 'px4' else 'the bridge'}, {m['calls']} calls: {_fmt(m['sample'])}")
            if ours is not None:
                print(f"  ratio, our whole cycle (UDP loopback) / one MAVSDK call: median "
                      f"{np.median(ours) / m['median_us']:.3f}, p99 {np.percentile(ours, 99) / m['p99_us']:.3f}")
        print(f"machine after MAVSDK: {_machine()}")
    if not args.skip_realtime:
        r = realtime_loop(args.controller, args.output, args.seconds, args.rt, args.rate, args.trigger)
        print(f"real-time flight: companion fly --rate {args.rate:g} --trigger {args.trigger}, streams at "
              f"{args.rate:g} Hz; scheduling: "
              f"{'SCHED_FIFO (companion 20, bridge 10), as deployed' if args.rt else 'default (SCHED_OTHER)'}")
        for line in r["lines"]:
            print(line)
        print(f"machine after the flight: {_machine()}")
    return 0


def _mavsdk_version() -> str:
    try:
        from importlib.metadata import version
        return version("mavsdk")
    except Exception:   # noqa: BLE001
        return "?"


if __name__ == "__main__":
    sys.exit(main())
