"""The companion's figures: cost per cycle, loop latency on loopback, sustained rate, memory.

    .venv/bin/python benchmarks/companion_cycle.py [--controller ndi_ftsmc] [--output attitude]
                                                   [--seconds 60] [--cycles 5000]

1. Cost per cycle, in-process, no sockets: the MAVLink frames of one control instant
   (ATTITUDE, HIGHRES_IMU, LOCAL_POSITION_NED, as the bridge packs them, from a simulated
   flight) → pymavlink decode → Telemetry → Measurement → controller (observer inside) →
   safety checks → setpoint encoded and packed. Median and p99 over --cycles cycles.
2. Loop latency and sustained rate on loopback: `sim-bridge run` (real time, 1 kHz physics,
   the streams at the 250 Hz the companion asks with SET_MESSAGE_INTERVAL) and `companion fly`
   as two processes over UDP 127.0.0.1. The bridge stamps each ATTITUDE it sends armed in
   OFFBOARD and the setpoint that answers it (same time_boot_ms) when it arrives: latency
   median/p99/max; a miss is an ATTITUDE not answered within one control period. The figures
   are the bridge's own (its JSON summary, "setpoint_latency"). Over --seconds of flight.
   A third, idle process (sleeps 1 ms at a time) reports the machine-wide stalls of the same
   run, so a late answer can be told from a machine that stopped everyone.
3. The companion process's resident memory in flight (VmRSS until touchdown) and the whole
   process's VmHWM (with the end-of-flight metrics), and whether torch got imported.

Targets (issue 5): cycle p99 <= 500 us, latency p99 <= 2 ms, 250 Hz for 60 s with < 0.1 %
misses, RSS <= 200 MB.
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


def cycle_cost(controller_name: str, output: str, cycles: int) -> dict:
    from pymavlink.dialects.v20 import common as mavlink2

    from companion.app.safety import SafetyMonitor
    from companion.app.settings import load_settings
    from companion.app.setpoints import encode_setpoint
    from companion.app.telemetry import Telemetry
    from companion.vehicle import load_vehicle
    from companion.control.registry import make_controller
    from sim_bridge.runner import run_closed_loop
    from sim_bridge.scenario import load_scenario

    vehicle = load_vehicle("f450")
    sc = load_scenario("case_c").with_duration(max(4.0, cycles / 250.0))
    log = run_closed_loop(sc, make_controller(controller_name, vehicle, None, output))
    traj = sc.make_trajectory()
    # the frames as the autopilot packs them
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = []
    for k in range(len(log)):
        t = float(log["t"][k])
        tb = int(round(t * 1000))
        e, g, p, v = log["meas_euler"][k], log["meas_gyro"][k], log["meas_pos"][k], log["meas_vel"][k]
        buf = tx.attitude_encode(tb, *e, *g).pack(tx)
        buf += tx.highres_imu_encode(int(round(t * 1e6)), 0.0, 0.0, -9.81, *g, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0,
                                     20.0, 0x1FFF).pack(tx)
        buf += tx.local_position_ned_encode(tb, *p, *v).pack(tx)
        frames.append((t, bytes(buf)))
    frames = frames[:cycles]
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    out = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    telem = Telemetry(1)
    safety = SafetyMonitor(load_settings()["safety"])
    ctrl = make_controller(controller_name, vehicle, None, output)
    hb = tx.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(tx)
    for m in rx.parse_buffer(hb):
        telem.handle(m, 0.0)
    costs = []
    cpu = []
    first = True
    perf = time.perf_counter
    cpu_now = time.thread_time
    for t, buf in frames:
        t0 = perf()
        c0 = cpu_now()
        for m in rx.parse_buffer(buf):
            telem.handle(m, t0)
        meas = telem.measurement()
        if first:
            ctrl.reset(meas)
            first = False
        ref = traj.sample(meas.t_s)
        safety.check_inputs(0.0, "attitude")
        safety.check_measurement(meas)
        res = ctrl.update(meas, ref)
        safety.check_output(res, meas.t_s)
        encode_setpoint(out, res.setpoint, int(round(meas.t_s * 1000)), 1, 1).pack(out)
        costs.append(perf() - t0)
        cpu.append(cpu_now() - c0)
    c = np.array(costs[50:]) * 1e6
    # CPU time of the thread excludes the time the OS had us descheduled (a loaded machine)
    u = np.array(cpu[50:]) * 1e6
    return {"cycles": int(c.size), "median_us": float(np.median(c)), "p99_us": float(np.percentile(c, 99)),
            "max_us": float(c.max()), "cpu_median_us": float(np.median(u)), "cpu_p99_us": float(np.percentile(u, 99))}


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


def realtime_loop(controller_name: str, output: str, seconds: float, rt: bool = False) -> dict:
    import yaml

    port = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="companion_bench_"))
    # If the OS starves a process for > 100 ms the companion (rightly) hands over to PX4 hold.
    # For a 60 s rate figure the age limit is relaxed to 2 s, so such stalls show up as
    # latency and misses instead of ending the flight.
    cfg = yaml.safe_load((ROOT / "configs" / "companion.yaml").read_text())
    cfg["safety"]["input_max_age_s"] = 2.0
    if os.environ.get("BENCH_NO_TLOG"):
        cfg["link"]["tlog"] = False
    cfg_path = tmp / "bench_companion.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    bridge_cmd = [sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "hover",
                  "--link", f"udpout://127.0.0.1:{port}", "--status-interval", "3600"]
    comp_cmd = [sys.executable, "-m", "companion.cli", "fly", "--config", str(cfg_path),
                "--link", f"udpin://127.0.0.1:{port}", "--scenario", "hover", "--duration", str(seconds),
                "--controller", controller_name, "--output", output, "--log", str(tmp), "--no-plots", "--quiet"]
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
        f"1 kHz physics, 250 Hz streams), {att} ATTITUDEs sent armed in OFFBOARD over {f(bsum.get('wall_time_s')):.1f} s "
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", default="ndi_ftsmc")
    ap.add_argument("--output", default="attitude", choices=("attitude", "rates", "actuators"))
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--rt", action="store_true",
                    help="run the companion SCHED_FIFO 20 as systemd/companion.service does (needs the right)")
    args = ap.parse_args()
    c = cycle_cost(args.controller, args.output, args.cycles)
    print(f"cycle cost ({args.controller}, {args.output}; decode -> estimate -> control -> encode), "
          f"{c['cycles']} cycles: median {c['median_us']:.0f} us, p99 {c['p99_us']:.0f} us, max {c['max_us']:.0f} us "
          f"(target p99 <= 500 us); thread CPU time: median {c['cpu_median_us']:.0f} us, p99 {c['cpu_p99_us']:.0f} us")
    print(f"machine load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (wall-clock figures include "
          "time the OS gave to other processes)")
    if not args.skip_realtime:
        r = realtime_loop(args.controller, args.output, args.seconds, args.rt)
        print(f"scheduling: {'SCHED_FIFO (companion 20, bridge 10), as deployed' if args.rt else 'default (SCHED_OTHER)'}")
        for line in r["lines"]:
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
