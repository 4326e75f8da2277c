"""The HIL benchmark through real PX4: ``sim-bridge px4-matrix``.

Every cell is one ``sim-bridge px4-session`` (a process of its own: the bridge's F450 physics,
PX4 v1.15.3 SITL, the flight, scored on the bridge's truth), one at a time, since PX4 SITL's
ports are fixed per network namespace:

    scenarios (nominal, case_a, case_b, case_c) x seeds x flights

the flights being the companion in ``rates`` and in ``attitude`` mode (over MAVLink), in
``thrust_torque`` (its torques through PX4's allocator, over PX4's uXRCE-DDS bridge: the session
runs the bridge on the wall clock, docs/companion.md "uXRCE-DDS") and stock PX4's position
control (``--flight px4-position``) on the same physics, wind and noise (the scenario's seed).
What each cell gives, read from its session folder:

* the true-state MSE (x, y, z, phi, theta, psi) over the trajectory's window as the session
  scores it (``<flight>/metrics.json``), and from ``px4_session.FROM_S`` on;
* the companion's safety trips, exit code and end reason (``companion/summary.json``);
* PX4's own estimate against the truth while airborne (``px4_estimate.json``, from PX4's ULog):
  position and heading RMS.

The table (mean ± sd over the seeds, the worst seed, the trips, PX4's estimate error; and the
companion's ratio to stock PX4 per axis) goes to ``matrix.json`` and ``matrix.md`` in ``--out``.
A cell that fails is kept in the table as failed (its exit code and the session's last lines),
never dropped: a benchmark that loses its bad flights flatters.

``--resume`` goes on with the ``matrix.json`` already in ``--out`` (a run interrupted, or one
whose cells failed for a reason outside the flight, such as a machine loaded by other work): a
cell that flew without error is read again from its folder, not flown; a failed or missing one
is flown, the failed attempt's folder kept beside it as ``<cell>.attempt<N>`` and its error in
the cell's ``earlier_attempts``, which the table counts ("re-flown"), so a re-flight is never
silent.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from companion import jsonio
from companion.progress import Progress

from .processes import stop_process

REPO = Path(__file__).resolve().parents[1]
MATRIX_FORMAT = "px4-matrix v1"
SCENARIOS = ("nominal", "case_a", "case_b", "case_c")
#: the flights of a cell: the companion's two MAVLink PX4 modes, its torque loop over PX4's
#: uXRCE-DDS bridge (thrust_torque: the agent is started by the session) and stock PX4's
#: position control
FLIGHTS = ("rates", "attitude", "thrust_torque", "px4-position")
AXES = ("x", "y", "z", "phi", "theta", "psi")
#: the seeds the benchmark flies by default (disjoint from the tuner's training seeds 3001-3003)
DEFAULT_SEEDS = (2024, 2025, 2026, 2027, 2028)


@dataclass(frozen=True)
class Cell:
    scenario: str
    seed: int
    flight: str

    @property
    def name(self) -> str:
        return f"{self.scenario}_s{self.seed}_{self.flight}"


@dataclass
class CellResult:
    cell: Cell
    exit_code: int
    wall_s: float
    mse_true: dict = field(default_factory=dict)          # axis -> m^2 / rad^2, the whole window
    mse_true_from: dict = field(default_factory=dict)     # from px4_session.FROM_S on
    window_s: list | None = None
    safety_trips: dict = field(default_factory=dict)
    end_reason: str | None = None
    px4_position_rms_m: dict = field(default_factory=dict)
    px4_heading_rms_deg: float | None = None
    error: str | None = None
    #: the errors of this cell's earlier, failed attempts (``--resume``), oldest first
    earlier_attempts: list = field(default_factory=list)

    @property
    def scored(self) -> bool:
        return bool(self.mse_true)

    def as_dict(self) -> dict:
        return {"scenario": self.cell.scenario, "seed": self.cell.seed, "flight": self.cell.flight,
                "exit_code": self.exit_code, "wall_s": self.wall_s, "mse_true": self.mse_true,
                "mse_true_from": self.mse_true_from, "window_s": self.window_s,
                "safety_trips": self.safety_trips, "end_reason": self.end_reason,
                "px4_position_rms_m": self.px4_position_rms_m, "px4_heading_rms_deg": self.px4_heading_rms_deg,
                "error": self.error, "earlier_attempts": list(self.earlier_attempts)}


def session_command(cell: Cell, out_dir: Path, duration_s: float | None, session_args: list[str]) -> list[str]:
    """The ``sim-bridge px4-session`` command line of one cell."""
    cmd = [sys.executable, "-m", "sim_bridge.cli", "px4-session", "--scenario", cell.scenario,
           "--seed", str(cell.seed), "--out", str(out_dir), "--no-plots"]
    if cell.flight == "px4-position":
        cmd += ["--flight", "px4-position"]
    else:
        cmd += ["--flight", "companion", "--output", cell.flight]
    if duration_s is not None:
        cmd += ["--duration", f"{duration_s:g}"]
    return cmd + list(session_args)


def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_cell(cell: Cell, out_dir: Path, exit_code: int, wall_s: float) -> CellResult:
    """What a finished session's folder says of its flight (missing files: not scored, and why)."""
    res = CellResult(cell, exit_code, wall_s)
    flight_dir = out_dir / ("px4_position" if cell.flight == "px4-position" else "companion")
    metrics = _load(flight_dir / "metrics.json")
    if metrics and (metrics.get("mse") or {}).get("true"):   # {} when no cycle reached the trajectory
        res.mse_true = {a: float(metrics["mse"]["true"][a]) for a in AXES if a in metrics["mse"]["true"]}
        res.window_s = metrics["mse"].get("window_s")
        # a flight shorter than px4_session.FROM_S has no samples after it
        res.mse_true_from = {a: float(v) for a, v in (metrics.get("mse_from") or {}).get("true", {}).items()}
    else:
        res.error = f"no scored flight ({flight_dir / 'metrics.json'} missing or unreadable)"
    summary = _load(flight_dir / "summary.json")
    if summary:
        res.safety_trips = dict(summary.get("safety_trips") or {})
        res.end_reason = summary.get("end_reason")
    est = _load(out_dir / "px4_estimate.json")
    if est:
        res.px4_position_rms_m = {k: float(v) for k, v in est["position_m"]["rms"].items()}
        res.px4_heading_rms_deg = float(est["attitude_deg"]["rms"]["heading"])
    return res


def run_cell(cell: Cell, out_dir: Path, duration_s: float | None, session_args: list[str],
             timeout_s: float) -> CellResult:
    """One session, its output in ``out_dir/session.out``; stopped by PID at ``timeout_s``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = session_command(cell, out_dir, duration_s, session_args)
    t0 = time.monotonic()
    with open(out_dir / "session.out", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            stop_process(proc)
            code = -1
    res = read_cell(cell, out_dir, code, time.monotonic() - t0)
    if code == -1:
        res.error = f"timed out after {timeout_s:g} s wall"
    elif code != 0 and res.error is None:
        res.error = f"px4-session exit {code}"
    if res.error:
        tail = (out_dir / "session.out").read_text(errors="replace").splitlines()[-5:]
        res.error += ": " + " | ".join(tail)
    return res


def _stats(values: list[float]) -> dict:
    n = len(values)
    if n == 0:
        return {"n": 0}
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return {"n": n, "mean": mean, "sd": sd, "worst": max(values)}


def summarize(results: list[CellResult]) -> dict:
    """Per scenario and flight: MSE statistics per axis over the seeds (worst seed named), the
    trips, the failed cells, PX4's estimate error; and the companion's ratio to stock PX4."""
    table: dict = {}
    for r in results:
        row = table.setdefault(r.cell.scenario, {}).setdefault(r.cell.flight, {
            "cells": 0, "scored": 0, "failed": [], "reflown": [], "trips": 0, "trip_cells": [], "_mse": {},
            "_est": [], "_hdg": []})
        row["cells"] += 1
        if r.earlier_attempts:
            row["reflown"].append({"seed": r.cell.seed, "earlier_errors": list(r.earlier_attempts)})
        if r.scored:
            row["scored"] += 1
            for a, v in r.mse_true.items():
                row["_mse"].setdefault(a, []).append((v, r.cell.seed))
        if r.error:
            row["failed"].append({"seed": r.cell.seed, "error": r.error})
        if r.safety_trips:
            row["trips"] += sum(int(v) for v in r.safety_trips.values())
            row["trip_cells"].append({"seed": r.cell.seed, "trips": r.safety_trips})
        if r.px4_position_rms_m:
            row["_est"].append(math.sqrt(sum(v * v for v in r.px4_position_rms_m.values())))
        if r.px4_heading_rms_deg is not None:
            row["_hdg"].append(r.px4_heading_rms_deg)
    for flights in table.values():
        for row in flights.values():
            row["mse_true"] = {}
            for a, vs in row.pop("_mse").items():
                s = _stats([v for v, _ in vs])
                s["worst_seed"] = max(vs)[1]
                row["mse_true"][a] = s
            row["px4_position_rms_m"] = _stats(row.pop("_est"))
            row["px4_heading_rms_deg"] = _stats(row.pop("_hdg"))
        base = flights.get("px4-position", {}).get("mse_true", {})
        for flight, row in flights.items():
            if flight == "px4-position" or not base:
                continue
            row["ratio_to_px4"] = {a: row["mse_true"][a]["mean"] / base[a]["mean"]
                                   for a in ("x", "y", "z") if a in row["mse_true"] and base.get(a, {}).get("mean")}
    return table


def markdown(table: dict, meta: dict) -> str:
    """The table as docs/evaluation.md shows it."""
    def fmt(s: dict) -> str:
        return f"{s['mean']:.2e} ± {s['sd']:.1e} ({s['worst']:.1e})" if s.get("n") else "—"

    lines = [f"Through real PX4 v1.15.3 (`{meta['command']}`, {meta['date']}): true-state MSE "
             f"[m²] over the trajectory, mean ± sd over seeds {meta['seeds']} (worst seed); trips: the "
             "companion's safety trips; PX4 est.: PX4's own position error (3-D RMS, m) and heading RMS (°) "
             "against the truth in flight, from its ULog.", "",
             "| scenario | flight | x | y | z | x, y, z / stock PX4 | trips | failed | PX4 est. pos / heading |",
             "|---|---|---|---|---|---|---|---|---|"]
    for sc, flights in table.items():
        for flight in FLIGHTS:
            row = flights.get(flight)
            if row is None:
                continue
            m = row["mse_true"]
            ratio = row.get("ratio_to_px4")
            lines.append(
                f"| {sc} | {flight} | " + " | ".join(fmt(m.get(a, {})) for a in ("x", "y", "z"))
                + " | " + (", ".join(f"{ratio[a]:.2f}" for a in ("x", "y", "z") if a in ratio) if ratio else "—")
                + f" | {row['trips']} | {len(row['failed'])}/{row['cells']}"
                + (f" ({len(row['reflown'])} re-flown)" if row.get("reflown") else "") + " | "
                + (f"{row['px4_position_rms_m']['mean']:.2f} / {row['px4_heading_rms_deg']['mean']:.1f}"
                   if row["px4_position_rms_m"].get("n") and row["px4_heading_rms_deg"].get("n") else "—") + " |")
    return "\n".join(lines) + "\n"


def previous_matrix(out: Path) -> dict | None:
    """The ``matrix.json`` in ``out`` (None where there is none); a file that is not a matrix's is
    an error naming it (a resume must not guess)."""
    path = out / "matrix.json"
    if not path.exists():
        return None
    doc = _load(path)
    if not isinstance(doc, dict) or doc.get("format") != MATRIX_FORMAT or not isinstance(doc.get("cells"), list):
        raise ValueError(f"{path}: not a {MATRIX_FORMAT} file")
    return doc


def check_resumable(doc: dict | None, duration_s: float | None, session_args: list[str], out: Path) -> None:
    """ValueError where the matrix to go on with (``out``'s) was flown otherwise than asked now
    (its cells and the new ones would not be one benchmark)."""
    if doc is None:
        return
    if doc.get("duration_s") != duration_s:
        raise ValueError(f"{out / 'matrix.json'}: its cells were flown with --duration {doc.get('duration_s')}, "
                         f"not {duration_s}")
    if list(doc.get("session_args") or []) != list(session_args):
        raise ValueError(f"{out / 'matrix.json'}: its cells were flown with the session arguments "
                         f"{doc.get('session_args')}, not {list(session_args)}")


def cells_by_name(doc: dict | None) -> dict[str, dict]:
    """A matrix document's cells by their name ({} for None)."""
    return {Cell(c["scenario"], int(c["seed"]), c["flight"]).name: c for c in (doc or {}).get("cells", [])}


def _set_aside(cell_dir: Path) -> Path:
    """Move a failed attempt's folder to ``<cell>.attempt<N>`` (the first free N)."""
    n = 1
    while cell_dir.with_name(f"{cell_dir.name}.attempt{n}").exists():
        n += 1
    dest = cell_dir.with_name(f"{cell_dir.name}.attempt{n}")
    cell_dir.rename(dest)
    return dest


def _kept(c: dict, out: Path) -> CellResult:
    cell = Cell(c["scenario"], int(c["seed"]), c["flight"])
    r = read_cell(cell, out / cell.name, int(c["exit_code"]), float(c["wall_s"]))
    r.error = c.get("error")
    r.earlier_attempts = list(c.get("earlier_attempts") or [])
    return r


def run_matrix(out: Path, scenarios, seeds, flights, duration_s: float | None, session_args: list[str],
               timeout_s: float, command: str = "sim-bridge px4-matrix", resume: bool = False) -> dict:
    """Fly every cell in turn; write ``matrix.json`` (every cell and the table) and ``matrix.md``
    after each, so an interrupted run keeps what it flew. ``resume``: the cells of the
    ``matrix.json`` already in ``out`` that flew without error are read again, not flown; the
    others are flown; its cells outside this selection stay in it (module docstring)."""
    cells = [Cell(sc, int(s), f) for sc in scenarios for s in seeds for f in flights]
    prev_doc = previous_matrix(out) if resume else None
    check_resumable(prev_doc, duration_s, session_args, out)
    before = cells_by_name(prev_doc)
    names = {c.name for c in cells}
    others = [_kept(c, out) for n, c in before.items() if n not in names]
    meta = {"command": command, "date": time.strftime("%Y-%m-%d", time.gmtime()), "seeds": list(seeds),
            "scenarios": list(scenarios), "flights": list(flights), "duration_s": duration_s,
            "session_args": list(session_args)}
    results: list[CellResult] = []
    doc: dict = {}

    def write() -> None:
        nonlocal doc
        # the earlier cells not reached yet stay in it as they were: an interrupted resume loses none
        done = {r.cell.name for r in results}
        pending = [_kept(c, out) for n, c in before.items() if n in names and n not in done]
        every = results + pending + others
        table = summarize(every)
        doc = {"format": MATRIX_FORMAT, **meta, "cells": [r.as_dict() for r in every], "table": table}
        (out / "matrix.json").write_text(jsonio.dumps(doc, indent=1) + "\n")
        (out / "matrix.md").write_text(markdown(table, meta))

    with Progress(len(cells), "px4-matrix", unit="sessions") as bar:
        for cell in cells:
            prev = before.get(cell.name)
            if prev is not None and not prev.get("error"):
                results.append(_kept(prev, out))
                bar.write(f"px4-matrix: {cell.name}: kept (flown before without error)")
                bar.update()
                continue
            earlier = list(prev.get("earlier_attempts") or []) + [prev["error"]] if prev is not None else []
            if prev is not None and (out / cell.name).exists():
                _set_aside(out / cell.name)
            r = run_cell(cell, out / cell.name, duration_s, session_args, timeout_s)
            r.earlier_attempts = earlier
            results.append(r)
            mse = ", ".join(f"{r.mse_true[a]:.2e}" for a in ("x", "y", "z") if a in r.mse_true) or "not scored"
            bar.write(f"px4-matrix: {cell.name}: MSE x, y, z {mse}; trips {r.safety_trips or 0}; "
                      f"{r.wall_s:.0f} s wall" + (f"; {r.error}" if r.error else "")
                      + (f" (re-flown: {len(earlier)} earlier attempt(s) failed)" if earlier else ""))
            bar.update()
            write()
    write()
    return doc


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "px4-matrix", help="the HIL benchmark through real PX4: scenarios x seeds x (rates, attitude, stock PX4)",
        description=__doc__)
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated scenario names")
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="comma-separated seeds")
    p.add_argument("--flights", default=",".join(FLIGHTS), help=f"comma-separated, of {', '.join(FLIGHTS)}")
    p.add_argument("--duration", type=float, default=None, help="seconds on the trajectory (default: all of it)")
    p.add_argument("--timeout", type=float, default=900.0, help="wall seconds a session may take")
    p.add_argument("--out", default=None, help="output directory (default logs/px4_matrix/<time>)")
    p.add_argument("--resume", action="store_true",
                   help="go on with --out's matrix.json: fly only its failed or missing cells (the "
                        "failed attempts kept and counted as re-flown)")
    p.add_argument("session_args", nargs="*", metavar="-- SESSION_ARG",
                   help="passed on to every px4-session (after --), e.g. -- --gains GAINS.yaml")
    p.set_defaults(func=handler)


def _csv(text: str, allowed=None, what: str = "") -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise ValueError(f"--{what}: empty")
    bad = [s for s in items if allowed is not None and s not in allowed]
    if bad:
        raise ValueError(f"--{what}: {', '.join(bad)} not of {', '.join(allowed)}")
    return items


def handler(args) -> int:
    try:
        scenarios = _csv(args.scenarios, what="scenarios")
        flights = _csv(args.flights, FLIGHTS, "flights")
        seeds = [int(s) for s in _csv(args.seeds, what="seeds")]
    except ValueError as exc:
        print(f"px4-matrix: {exc}", file=sys.stderr)
        return 2
    if args.resume and not args.out:
        print("px4-matrix: --resume needs --out (the matrix to go on with)", file=sys.stderr)
        return 2
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = Path(args.out or f"logs/px4_matrix/{stamp}").absolute()
    out.mkdir(parents=True, exist_ok=True)
    try:
        prev = previous_matrix(out) if args.resume else None
        check_resumable(prev, args.duration, args.session_args, out)
    except ValueError as exc:
        print(f"px4-matrix: --resume: {exc}", file=sys.stderr)
        return 2
    before = cells_by_name(prev)
    n = len(scenarios) * len(seeds) * len(flights)
    kept = sum(1 for c in before.values() if not c.get("error") and c["scenario"] in scenarios
               and int(c["seed"]) in seeds and c["flight"] in flights)
    print(f"px4-matrix: {n} sessions" + (f" ({kept} kept from {out / 'matrix.json'})" if args.resume else "")
          + f", one at a time; out {out}", flush=True)
    doc = run_matrix(out, scenarios, seeds, flights, args.duration, args.session_args, args.timeout,
                     command="sim-bridge px4-matrix " + " ".join(sys.argv[2:]), resume=args.resume)
    print((out / "matrix.md").read_text(), end="")
    print(f"px4-matrix: {out / 'matrix.json'}")
    failed = sum(1 for c in doc["cells"] if c["error"])
    return 0 if failed == 0 else 1
