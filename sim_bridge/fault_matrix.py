"""The fault matrix (issue 14): the companion flies the bridge through ``sim_bridge.faultlink``
with one fault switched on in flight, and what each side did is measured.

    python -m sim_bridge.fault_matrix [--fault NAME ...] [--out DIR]    # prints the table

Each run is three things on 127.0.0.1 free ports: ``sim-bridge run`` in **real time** (a fault
is about time: in lockstep the companion is the vehicle's clock, so a lost ATTITUDE would stop
the vehicle instead of letting it fly on, which no vehicle does), the relay in this process,
and ``companion fly`` (the paper's circle, ``DURATION_S`` on it, then the landing), SCHED_FIFO
where this process may (``RT_PRIORITY``: the companion as deployed, the bridge as the
autopilot's own processor, the relay as the wire; ``--no-rt`` for default scheduling). The link is
clean until the companion says it is flying; the fault is then switched on both ways (an
outage starts 1 s later). Measured: the companion's exit and end reason, its safety trips,
what the bridge (the emulated PX4) did (mode changes from its truth log, the offboard-loss
failsafe and when), the true tracking error (the bridge's truth against the companion's
reference, on the vehicle clock), whether the vehicle ended landed and disarmed or holding,
and the relay's counters.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.progress import Progress

from .bridge.harness import REPO
from .faultlink import FaultModel, FaultSpec, relay
from .processes import BRIDGE_RT_PRIORITY, COMPANION_RT_PRIORITY, RELAY_RT_PRIORITY, fifo_preexec, free_udp_port, rt_permitted

DURATION_S = 3.0
#: the companion's input-age limit in these real-time flights. Its default is 0.1 s; the
#: shared 2-core test machine has shown whole-machine stalls of 110-190 ms (docs/companion.md),
#: which are real stale inputs and would end any flight, faulty link or not.
INPUT_MAX_AGE_S = 0.25
OUTAGE_START_S = 1.0        # after the companion says it is flying
TIMEOUT_S = 150.0
#: SCHED_FIFO priorities, where this process may use them (root or CAP_SYS_NICE): the companion
#: as deployed (systemd/companion.service: FIFO 20), the bridge standing in for the autopilot's
#: own processor (FIFO 10, as benchmarks/companion_cycle.py --rt), the relay, standing in for
#: the wire, above both (it runs in this process, for the flight only). A real-time flight
#: under default scheduling on a loaded machine is a flight through the machine's stalls: on
#: the shared 2-core test machine at load 4-12 (2026-12-23) the clean link tripped the tilt
#: check in 3 of 5 flights (cycle p99 18 ms), the tree of 2026-12-17 (96224b2) in 3 of 3.
RT_PRIORITY = {"companion": COMPANION_RT_PRIORITY, "bridge": BRIDGE_RT_PRIORITY, "relay": RELAY_RT_PRIORITY}




@dataclass(frozen=True)
class Fault:
    name: str
    what: str
    spec: FaultSpec
    outage_s: float = 0.0


FAULTS = {f.name: f for f in (
    Fault("none", "clean link", FaultSpec()),
    Fault("loss5", "5 % loss", FaultSpec(loss=0.05)),
    Fault("loss20", "20 % loss", FaultSpec(loss=0.20)),
    Fault("delay20", "20 ms delay", FaultSpec(delay_s=0.020)),
    Fault("delay100", "100 ms delay", FaultSpec(delay_s=0.100)),
    Fault("outage2", "2 s outage", FaultSpec(), outage_s=2.0),
    Fault("corrupt", "corruption 1e-4/byte", FaultSpec(corrupt_per_byte=1e-4)),
    Fault("duplicate", "5 % duplicated", FaultSpec(duplicate=0.05)),
    Fault("reorder", "5 % reordered (5 ms)", FaultSpec(reorder=0.05, reorder_hold_s=0.005)),
)}


def _mode_name(main: float, sub: float) -> str:
    from .bridge.modes import MODES

    for name, (m, s) in MODES.items():
        if m == main and s == sub:
            return name
    return f"{int(main)}/{int(sub)}"


async def _read_lines(stream, sink: list[str], needle: str, found: asyncio.Event) -> None:
    while True:
        line = await stream.readline()
        if not line:
            return
        text = line.decode(errors="replace")
        sink.append(text)
        if needle in text:
            found.set()


async def fly_with_fault(fault: Fault, work: Path, seed: int = 1, duration_s: float = DURATION_S,
                         extra_companion: tuple[str, ...] = (), rt: bool | None = None) -> dict:
    """One flight through the faulty link; the measured outcome (see the module docstring).
    ``rt``: SCHED_FIFO as :data:`RT_PRIORITY` (default: where permitted)."""
    return (await fly_with_faults([(fault, work)], seed, duration_s, extra_companion, rt))[0]


async def fly_with_faults(flights: list[tuple[Fault, Path]], seed: int = 1, duration_s: float = DURATION_S,
                          extra_companion: tuple[str, ...] = (), rt: bool | None = None, jobs: int = 1) -> list[dict]:
    """:func:`fly_with_fault` for each (fault, folder) of ``flights``, ``jobs`` at a time (each
    its own bridge, companion and relay on ports of its own; the relays share this process,
    whose scheduling is set once for them all); the outcomes in the order of ``flights``."""
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    rt = rt_permitted() if rt is None else rt
    saved_sched = (os.sched_getscheduler(0), os.sched_getparam(0)) if rt else None
    if rt:
        fifo_preexec(RT_PRIORITY["relay"])()
    slots = asyncio.Semaphore(jobs)

    async def one(fault: Fault, work: Path) -> dict:
        async with slots:
            work.mkdir(parents=True, exist_ok=True)
            res = await _fly(fault, work, seed, duration_s, extra_companion, rt)
        out = _measure(fault, *res)
        out["scheduling"] = "SCHED_FIFO (companion 20, bridge 10, relay 30)" if rt else "default (SCHED_OTHER)"
        out["jobs"] = jobs
        return out

    try:
        return list(await asyncio.gather(*(one(f, w) for f, w in flights)))
    finally:
        if saved_sched is not None:
            os.sched_setscheduler(0, *saved_sched)


async def _fly(fault: Fault, work: Path, seed: int, duration_s: float, extra_companion: tuple[str, ...],
               rt: bool):
    p_relay, p_comp = free_udp_port(), free_udp_port()
    truth, log_dir = work / "truth.npz", work / "companion"
    rngs = [np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(seed).spawn(2)]
    down, up = FaultModel(FaultSpec(), rngs[0]), FaultModel(FaultSpec(), rngs[1])
    stop = asyncio.Event()
    ready = asyncio.Event()
    relay_task = asyncio.create_task(relay(f"udpin://127.0.0.1:{p_relay}", f"udpout://127.0.0.1:{p_comp}", down, up,
                                           out=open(os.devnull, "w"), stop=stop, on_ready=lambda r: ready.set()))
    await ready.wait()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    if "--config" not in extra_companion:
        # no take-off phase: the fault is on from the first commanded cycle, the circle's start
        # from the ground, for DURATION_S (the matrix of docs/reliability.md was measured so)
        cfg = work / "companion.yaml"
        cfg.write_text("flight:\n  takeoff: none\n")
        extra_companion = ("--config", str(cfg), *extra_companion)
    comp = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companion.cli", "fly", "--link", f"udpin://127.0.0.1:{p_comp}", "--log", str(log_dir),
        "--no-plots", "--no-evaluation", "--quiet", "--scenario", "nominal", "--duration", str(duration_s),
        "--input-max-age", str(INPUT_MAX_AGE_S), *extra_companion, cwd=str(REPO), env=env,
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE,
        preexec_fn=fifo_preexec(RT_PRIORITY["companion"]) if rt else None)
    bridge = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_bridge.cli", "run", "--scenario", "nominal", "--status-interval", "3600",
        "--link", f"udpout://127.0.0.1:{p_relay}", "--log", str(truth), cwd=str(REPO), env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        preexec_fn=fifo_preexec(RT_PRIORITY["bridge"]) if rt else None)
    lines: list[str] = []
    flying = asyncio.Event()
    reader = asyncio.create_task(_read_lines(comp.stderr, lines, "companion: flight: flying", flying))
    t_on = None
    try:
        waiter = asyncio.create_task(comp.wait())
        fly_wait = asyncio.create_task(flying.wait())
        await asyncio.wait({waiter, fly_wait}, timeout=TIMEOUT_S, return_when=asyncio.FIRST_COMPLETED)
        if flying.is_set():
            t_on = down.now_s
            spec = fault.spec
            if fault.outage_s:
                spec = dataclasses.replace(spec, outages=((t_on + OUTAGE_START_S, t_on + OUTAGE_START_S
                                                           + fault.outage_s),))
            down.spec = spec.check()
            up.spec = spec
        await asyncio.wait_for(waiter, TIMEOUT_S)
        fly_wait.cancel()
        await reader
    finally:
        if comp.returncode is None:
            comp.kill()
            await comp.wait()
        if bridge.returncode is None:
            os.kill(bridge.pid, signal.SIGINT)
        try:
            b_out, b_err = await asyncio.wait_for(bridge.communicate(), 30)
        except asyncio.TimeoutError:
            os.kill(bridge.pid, signal.SIGKILL)
            b_out, b_err = await bridge.communicate()
        stop.set()
        link_counters = await relay_task
    bsum = None
    for line in reversed(b_out.decode(errors="replace").splitlines()):
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("event") == "summary":
            bsum = d
            break
    return comp.returncode, lines, bsum, log_dir, truth, link_counters, t_on


def _measure(fault, rc, lines, bsum, log_dir: Path, truth: Path, relay_counters, t_on) -> dict:
    from companion.app.signals import has_signal_log, read_signals
    from .runner import FlightLog

    summary = json.loads((log_dir / "summary.json").read_text()) if (log_dir / "summary.json").exists() else {}
    events = [json.loads(x) for x in (log_dir / "events.jsonl").read_text().splitlines() if x.strip()] \
        if (log_dir / "events.jsonl").exists() else []
    out = {"fault": fault.name, "what": fault.what, "exit_code": rc, "end_reason": summary.get("end_reason"),
           "final_phase": summary.get("final_phase"), "safety_trips": summary.get("safety_trips", {}),
           "companion_stderr_tail": "".join(lines[-15:]), "relay": relay_counters,
           "rejected_messages": summary.get("rejected_messages", {}), "link_stats": summary.get("link_stats", {}),
           "bridge_counters": (bsum or {}).get("counters", {}), "bridge_final_mode": (bsum or {}).get("mode"),
           "bridge_armed": (bsum or {}).get("armed")}
    # when the fault came on, in vehicle time: the companion's "flight" event
    t_fly = next((e["t_vehicle_s"] for e in events if e["kind"] == "flight"), None)
    out["safety_events"] = [(e["t_vehicle_s"], e["message"]) for e in events if e["kind"] == "safety"]
    out["takeovers"] = [(e["t_vehicle_s"], e["message"]) for e in events if e["kind"] == "takeover"]
    out["t_fly_s"] = t_fly
    if not truth.exists():
        return out
    tr = FlightLog.load(truth)
    t = tr["t"]
    main, sub = tr.signals["mode_main"], tr.signals["mode_sub"]
    modes = []
    for i in range(len(t)):
        name = _mode_name(main[i], sub[i])
        if not modes or modes[-1][1] != name:
            modes.append((float(t[i]), name))
    out["bridge_modes"] = modes
    # the offboard-loss failsafe: OFFBOARD → the COM_OBL_RC_ACT mode while armed, without
    # a companion command; judged by the bridge's offboard freshness flag going false in OFFBOARD
    fresh = tr.signals["offboard_fresh"]
    armed = tr.signals["armed"]
    lost = [float(t[i]) for i in range(1, len(t)) if fresh[i - 1] > 0.5 and fresh[i] < 0.5 and armed[i] > 0.5
            and main[i - 1] == 6]
    out["offboard_lost_at_s"] = lost
    out["truth_landed_disarmed"] = bool(tr["on_ground"][-1]) and not bool(armed[-1])
    # true tracking error during FLY (the companion's reference is in the bridge's frame)
    if has_signal_log(log_dir):
        sig = read_signals(log_dir, columns=["phase", "ref_x", "ref_y", "ref_z"])
        fly = np.array([p == "FLY" for p in sig["phase"]], dtype=bool) & np.isfinite(sig.get("ref_x", np.full(len(sig["t_s"]), np.nan)))
        if fly.any():
            ts = sig["t_s"][fly]
            ref = np.stack([sig["ref_x"][fly], sig["ref_y"][fly], sig["ref_z"][fly]], axis=1)
            pos = np.stack([np.interp(ts, t, tr["pos"][:, k]) for k in range(3)], axis=1)
            err = np.linalg.norm(pos - ref, axis=1)
            out["track_rms_m"] = float(np.sqrt(np.mean(err ** 2)))
            out["track_max_m"] = float(err.max())
            out["fly_rows"] = int(fly.sum())
        tilt = np.degrees(np.arccos(np.clip(np.cos(tr["euler"][:, 0]) * np.cos(tr["euler"][:, 1]), -1, 1)))
        out["tilt_max_deg"] = float(tilt.max())
    return out


def table_row(r: dict) -> str:
    trips = ", ".join(f"{k} {v}" for k, v in r["safety_trips"].items()) or "none"
    lost = r.get("offboard_lost_at_s") or []
    fs = "none"
    if lost:
        modes_after = [m for tt, m in r.get("bridge_modes", []) if tt >= lost[0] - 1e-9]
        fs = f"offboard lost at t {lost[0]:.2f} s → {' → '.join(modes_after[:3])}"
    end = "landed, disarmed" if r.get("truth_landed_disarmed") else f"{r.get('bridge_final_mode')}, " \
        f"{'armed' if r.get('bridge_armed') else 'disarmed'}"
    rms = r.get("track_rms_m", math.nan)
    mx = r.get("track_max_m", math.nan)
    d = r["relay"]["down"]
    u = r["relay"]["up"]
    faults = (f"↓ lost {d['dropped_loss'] + d['dropped_outage']}, dup {d['duplicated']}, reord {d['reordered']}, "
              f"corrupt {d['corrupted_bytes']} B; ↑ lost {u['dropped_loss'] + u['dropped_outage']}")
    ls = r.get("link_stats", {})
    rej = r.get("rejected_messages", {})
    comp_seen = (f"bad CRC {ls.get('rx_bad_crc', 0)}, parse {ls.get('rx_parse_errors', 0)}, "
                 f"stale {sum(v for k, v in rej.items() if k.startswith('stale'))}")
    end_reason = (r.get("end_reason") or "").split(";")[0]
    return (f"| {r['what']} | {r['exit_code']} {end_reason} | {trips} | {rms:.3f} / {mx:.3f} | "
            f"{r.get('tilt_max_deg', math.nan):.1f} | {fs} | {end} | {faults} | {comp_seen} |")


TABLE_HEADER = ("| fault (in flight, both ways) | companion exit, end | companion safety trips | true tracking "
                "RMS / max in FLY [m] | max tilt [°] | PX4 (bridge) failsafe | vehicle at the end | relay did | "
                "companion counted |\n|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fault", action="append", choices=sorted(FAULTS), help="default: all")
    ap.add_argument("--out", default=None, help="keep the logs here (default: a temporary directory)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print each result as JSON too")
    ap.add_argument("--output", choices=("rates", "attitude", "actuators"), default=None,
                    help="the companion's output (default: its configuration's, rates)")
    ap.add_argument("--no-rt", action="store_true",
                    help="default scheduling even where SCHED_FIFO is permitted (see RT_PRIORITY)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="flights at a time (default 1, as the table of docs/reliability.md was measured)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    names = args.fault or list(FAULTS)
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fault_matrix_"))
    extra = ("--output", args.output) if args.output else ()
    rt = False if args.no_rt else None
    print(TABLE_HEADER)
    # faults flown / all, elapsed, ETA: on a terminal only (companion/progress.py)
    with Progress(len(names), "fault matrix", unit="faults") as bar:
        for i in range(0, len(names), args.jobs):
            batch = names[i:i + args.jobs]
            bar.set_note(", ".join(batch))
            rows = asyncio.run(fly_with_faults([(FAULTS[n], base / n) for n in batch], seed=args.seed,
                                               extra_companion=extra, rt=rt, jobs=args.jobs))
            for r in rows:
                bar.write(table_row(r))
                if args.json:
                    bar.write(json.dumps({k: v for k, v in r.items() if k != "companion_stderr_tail"}))
                bar.update()
    print(f"\n(scheduling: {r['scheduling']}, {args.jobs} at a time; load average {os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
