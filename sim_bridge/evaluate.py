"""``sim-bridge evaluate``: fly controllers through scenarios in-process and score them.

    sim-bridge evaluate --scenario all [--controller NAME ...] [--vehicle PATH] [--gains PATH]
                        [--output attitude|rates|actuators] [--duration S] [--skip S]
                        [--setup ground|paper|both] [--no-takeoff] [--seeds N] [--jobs N]
                        [--save-logs] [--no-plots] [--profile] --out DIR
    sim-bridge evaluate --tables --setup both --seeds 10 --jobs 2 --no-plots --out DIR

``--tables`` flies the paper's Tables 3-4 (nominal: the proposed method, the single-layer
observer and the PID; Cases A, B: the proposed method; Case C: all three). ``--setup``: the
``ground`` set-up (the default) starts on the ground and flies a take-off phase first
(companion.takeoff, as ``companion fly`` does: climb to the trajectory's first point 1 m up,
settle, then the trajectory's clock starts; ``--no-takeoff``: the trajectory from t = 0 on the
ground); the ``paper`` set-up (reported as ``paper_<scenario>``) starts in free flight at the
first point at the hover equilibrium with no ground, as the paper's simulation. The MSE window
is the trajectory (from its start + ``--skip``); metrics.json also has it without the first
10 s (``after_10s``) and, with the take-off phase, its report (lift-off, trajectory start,
overshoot, peak tilt). A scenario without random streams (nominal) is flown once whatever
``--seeds`` says. ``--profile`` profiles one flight per controller and flies nothing else.

``--scenario all`` is the paper's four (nominal, case_a, case_b, case_c); names or paths may
also be given, comma-separated or repeated. Without ``--controller`` every registered
controller (companion.control.registry) flies the same seeded flights. For each scenario it
prints the eq. 43 MSE table (rows x, y, z, φ, θ, ψ; per controller the honest ``true`` metric,
the paper's ``est.`` metric, the paper's published number and est./paper), the rate RMSE, and
writes ``DIR/metrics.json`` and PNG figures in ``DIR/<scenario>/``. The same command gives the
same metrics.json, bit for bit (wall-clock times are printed, never written to it).

``--seeds N`` flies every scenario with N seeds (the scenario's own seed and the N − 1 after
it: wind, gusts and noise change, nothing else): the tables then give the mean over the seeds,
and a spread table per scenario the standard deviation and the worst seed per axis;
metrics.json keeps every seed's numbers. Figures are drawn for the scenario's own seed.

Bad input (unknown scenario or controller, a bad config file, a bad number) → one message,
exit code 2, nothing flown.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from companion import jsonio
from companion.config import EXIT_CONFIG_ERROR, ConfigError
from companion.messages import OutputMode
from companion.progress import Progress
from companion.vehicle import load_vehicle

from companion.control import registry
from companion.analysis.metrics import AXES, RATE_AXES, mse_table, takeoff_report
from companion.takeoff import TakeoffSettings
from .paper_reference import paper_numbers
from .runner import run_closed_loop
from .scenario import PAPER_SCENARIOS, load_scenario

_GREEK = {"x": "x", "y": "y", "z": "z", "phi": "φ", "theta": "θ", "psi": "ψ"}


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="fly controllers through scenarios in-process; print and save the MSE tables",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", action="append", default=None,
                   help="scenario name or path, comma-separated or repeated; 'all' = nominal,case_a,case_b,case_c")
    p.add_argument("--tables", action="store_true",
                   help="the paper's Tables 3-4: nominal with ndi_ftsmc, ndi_ftsmc_slnn, cascaded_pid; Cases A, B "
                        "with ndi_ftsmc; Case C with all three (instead of --scenario/--controller)")
    p.add_argument("--setup", action="append", default=None,
                   help="ground (on the ground, a take-off phase, then the trajectory; the default), paper (the "
                        "paper's: free flight at the first point at the hover equilibrium, no ground; reported as "
                        "paper_<scenario>), or both; comma-separated or repeated")
    p.add_argument("--no-takeoff", action="store_true",
                   help="ground set-up without the take-off phase: the trajectory's clock runs from t = 0 on the "
                        "ground (the reference runs away while the vehicle lifts off)")
    p.add_argument("--controller", action="append", default=None,
                   help="registered controller (repeatable); default: all of " + ", ".join(registry.CONTROLLERS))
    p.add_argument("--vehicle", default=None, help="nominal vehicle file (default: the scenario's)")
    p.add_argument("--gains", default=None, help="gains file for the controllers that take one (configs/gains/)")
    p.add_argument("--output", default="actuators", choices=[m.value for m in OutputMode],
                   help="what the controllers send to the emulated PX4 (default actuators)")
    p.add_argument("--duration", type=float, default=None, help="override each scenario's duration [s]")
    p.add_argument("--skip", type=float, default=0.0,
                   help="leave the first SKIP seconds out of the MSE (default 0: the whole flight)")
    p.add_argument("--profile", action="store_true", help="profile one flight per controller (cProfile) and print it")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="fly each scenario with N seeds (its own and the N-1 after it); tables give the mean, "
                        "the spread and the worst seed (default 1)")
    p.add_argument("--jobs", type=int, default=1, help="flights in parallel processes (results are identical)")
    p.add_argument("--save-logs", action="store_true", help="also write each flight's log as DIR/<scenario>/<controller>.npz")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--out", default="out/eval", help="output directory (default out/eval)")
    p.set_defaults(func=run)


def _scenario_names(values: list[str]) -> list[str]:
    names: list[str] = []
    for v in values:
        for part in v.split(","):
            part = part.strip()
            if not part:
                continue
            for n in (PAPER_SCENARIOS if part == "all" else (part,)):
                if n not in names:
                    names.append(n)
    return names


_RUN_META_KEYS = ("seed", "start", "trajectory_start_s", "duration_s", "cycles", "control_rate_hz", "physics_rate_hz", "inner_rate_hz", "integrator",
                  "parameter_variation", "nonfinite_outputs", "controller_errors", "fallback_cycles",
                  "px4_rejected_setpoints", "diverged")


def _fly(job: tuple) -> dict:
    """One flight, scored where it flew (top level so a process pool can run it); the log
    itself comes back only when it is needed (figures, --save-logs), so many seeds do not
    hold every flight in memory."""
    label, scenario, ctrl_name, vehicle, gains, mode, skip_s, keep_log, takeoff = job
    controller = registry.make_controller(ctrl_name, vehicle, gains, mode)
    t0 = time.perf_counter()
    log = run_closed_loop(scenario, controller, vehicle, takeoff=takeoff)
    wall = time.perf_counter() - t0
    # the MSE window: from the trajectory's start (after the take-off phase) + skip
    t_traj = log.meta.get("trajectory_start_s")
    if t_traj is None:   # the take-off never ended (the flight diverged before): score what there is
        t_traj = 0.0
    metrics = mse_table(log, t_traj + skip_s)
    metrics["takeoff"] = takeoff_report(log)
    # the same flight without the trajectory's first 10 s (its start transient: the paper's
    # circle asks 1.26 m/s at once of a vehicle at rest), to measure what that start costs
    if log.meta["duration_s"] > skip_s + LATE_WINDOW_S:
        late = mse_table(log, t_traj + skip_s + LATE_WINDOW_S)
        metrics["after_10s"] = {"true": late["true"], "estimated": late["estimated"]}
    else:
        metrics["after_10s"] = None
    return {"scenario": label, "seed": scenario.seed, "controller": ctrl_name,
            "metrics": metrics, "run": {k: log.meta.get(k) for k in _RUN_META_KEYS},
            "output_mode": log.meta.get("output_mode"), "first_controller_error": log.meta.get("first_controller_error"),
            "sim_s": len(log) / log.meta["control_rate_hz"], "wall_s": wall, "log": log if keep_log else None}


def aggregate_seeds(per_seed: dict[int, dict]) -> dict:
    """Per-seed mse_table results → their mean (same layout as one mse_table) and, per metric
    and axis, the spread: mean, population standard deviation, min, max and the worst seed."""
    seeds = list(per_seed)
    first = per_seed[seeds[0]]

    def stats(values: list[float | None], keyed: list[int]) -> dict:
        vals = [v for v in values if v is not None and math.isfinite(v)]
        if len(vals) != len(values) or not vals:
            return {"mean": None, "std": None, "min": None, "max": None, "worst_seed": None, "n": len(vals)}
        mean = math.fsum(vals) / len(vals)
        std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / len(vals))
        worst = max(range(len(vals)), key=lambda i: vals[i])
        return {"mean": mean, "std": std, "min": min(vals), "max": max(vals), "worst_seed": keyed[worst],
                "n": len(vals)}

    mean: dict = {"estimate_source": first["estimate_source"], "window_s": first["window_s"],
                  "samples": first["samples"]}
    spread: dict = {}
    for metric in ("true", "estimated"):
        spread[metric] = {a: stats([per_seed[k][metric][a] for k in seeds], seeds) for a in AXES}
        mean[metric] = {a: spread[metric][a]["mean"] for a in AXES}
    rr_mean: dict = {}
    spread["rate_rmse"] = {}
    for src in ("observer", "gyro"):
        if first["rate_rmse"].get(src) is None:
            rr_mean[src] = None
            continue
        spread["rate_rmse"][src] = {k: stats([per_seed[s]["rate_rmse"][src][k] for s in seeds], seeds)
                                    for k in RATE_AXES}
        rr_mean[src] = {k: spread["rate_rmse"][src][k]["mean"] for k in RATE_AXES}
    mean["rate_rmse"] = rr_mean
    h = [per_seed[k]["observer_healthy_fraction"] for k in seeds]
    mean["observer_healthy_fraction"] = None if any(v is None for v in h) else math.fsum(h) / len(h)
    mean["takeoff"] = aggregate_takeoff([per_seed[k].get("takeoff") for k in seeds], seeds)
    lates = [per_seed[k].get("after_10s") for k in seeds]
    if all(v is not None for v in lates):
        mean["after_10s"] = {m: {a: math.fsum(v[m][a] for v in lates) / len(lates) for a in AXES}
                             for m in ("true", "estimated")}
    else:
        mean["after_10s"] = None
    return {"mean": mean, "spread": spread}


#: the late window of metrics["after_10s"]: from this long after the trajectory's start
LATE_WINDOW_S = 10.0

_TAKEOFF_KEYS = ("liftoff_s", "trajectory_start_s", "overshoot_m", "peak_tilt_deg", "peak_tilt_first_5s_deg")


def aggregate_takeoff(reports: list[dict | None], seeds: list[int]) -> dict | None:
    """Take-off reports of several seeds → per figure the mean, the worst (largest) and its
    seed, and how many timed out. None if the flights had no take-off phase."""
    if not reports or any(r is None for r in reports):
        return None
    out: dict = {"seeds": len(reports), "timed_out": sum(1 for r in reports if r["timed_out"])}
    for k in _TAKEOFF_KEYS:
        vals = [r[k] for r in reports]
        if any(v is None for v in vals):
            out[k] = None
            continue
        i = max(range(len(vals)), key=lambda j: vals[j])
        out[k] = {"mean": math.fsum(vals) / len(vals), "max": vals[i], "worst_seed": seeds[i]}
    return out


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.2e}"


def format_table(scenario_name: str, description: str, results: dict[str, dict]) -> str:
    """The eq. 43 table of one scenario: rows axes, per controller true / est. / paper / est./paper."""
    names = list(results)
    col_w = 10
    lines = [f"== {scenario_name}: {description}".rstrip()]
    head1 = "      " + "".join(f"{n[:4 * col_w - 1]:<{4 * col_w}}" for n in names)
    head2 = "axis  " + "".join(f"{'true':>{col_w}}{'est.':>{col_w}}{'paper':>{col_w}}{'est/paper':>{col_w}}" for _ in names)
    lines += [head1.rstrip(), head2]
    for a in AXES:
        row = f"{_GREEK[a]:<6}"
        for n in names:
            r = results[n]
            paper = (r.get("paper") or {}).get(a)
            est = r["metrics"]["estimated"][a]
            ratio = f"{est / paper:.3g}" if paper and math.isfinite(est) else "—"
            row += f"{_fmt(r['metrics']['true'][a]):>{col_w}}{_fmt(est):>{col_w}}{_fmt(paper):>{col_w}}{ratio:>{col_w}}"
        lines.append(row)
    lines.append("rate RMSE [rad/s] (p, q, r):")
    for n in names:
        rr = results[n]["metrics"]["rate_rmse"]
        obs = rr.get("observer")
        gyro = rr.get("gyro")
        o = "estimate " + ", ".join(f"{obs[k]:.4f}" for k in RATE_AXES) if obs else "no rate estimate"
        g = ", ".join(f"{gyro[k]:.4f}" for k in RATE_AXES) if gyro else "—"
        lines.append(f"  {n}: {o}; raw gyro {g}")
    for n in names:
        r = results[n]
        notes = [f"est. = error of the {r['metrics']['estimate_source']}"]
        if r.get("paper_label"):
            notes.append(f"paper = {r['paper_label']}")
        run = r["run"]
        for key, label in (("nonfinite_outputs", "non-finite outputs"), ("controller_errors", "controller errors"),
                           ("fallback_cycles", "fallback cycles")):
            if run.get(key):
                notes.append(f"{label}: {run[key]}")
        if run.get("diverged"):
            notes.append(f"DIVERGED {run['diverged'].splitlines()[0]}")
        lines.append(f"  {n} ({r['output_mode']}): " + "; ".join(notes))
    return "\n".join(lines)


def format_spread(scenario_name: str, seeds: list[int], results: dict[str, dict]) -> str:
    """Per controller and axis: the true-state MSE's mean ± standard deviation over the seeds
    and the worst seed; then the observer's rate RMSE the same way."""
    col_w = 38
    names = list(results)
    lines = [f"-- {scenario_name}: true-state MSE over {len(seeds)} seeds ({seeds[0]}..{seeds[-1]}): "
             "mean ± sd, worst (seed)"]
    lines.append("axis  " + "".join(f"{n[:col_w - 1]:<{col_w}}" for n in names).rstrip())

    def cell(st: dict) -> str:
        if st["mean"] is None:
            return "—"
        return f"{st['mean']:.2e} ± {st['std']:.1e}, {st['max']:.1e} ({st['worst_seed']})"
    for a in AXES:
        lines.append(f"{_GREEK[a]:<6}" + "".join(f"{cell(results[n]['spread']['true'][a]):<{col_w}}"
                                                for n in names).rstrip())
    for n in names:
        obs = results[n]["spread"]["rate_rmse"].get("observer")
        if obs:
            lines.append(f"  {n} rate RMSE [rad/s]: " + "; ".join(
                f"{k} {obs[k]['mean']:.4f} ± {obs[k]['std']:.4f} (worst {obs[k]['max']:.4f}, seed {obs[k]['worst_seed']})"
                for k in RATE_AXES))
    return "\n".join(lines)


def format_summary(report: dict) -> str:
    """The paper's layout: per controller, rows axes, columns scenarios (Table 3 = nominal,
    Table 4 = Cases A–C), each with the true and estimated MSE and the paper's number."""
    scen = list(report["scenarios"])
    col_w = 10
    lines = []
    ctrls: list[str] = []
    for s in scen:
        for c in report["scenarios"][s]["controllers"]:
            if c not in ctrls:
                ctrls.append(c)
    for c in ctrls:
        lines.append(f"-- {c}: eq. 43 MSE, true / est. / paper per scenario")
        lines.append("      " + "".join(f"{s[:3 * col_w - 1]:<{3 * col_w}}" for s in scen).rstrip())
        lines.append("axis  " + "".join(f"{'true':>{col_w}}{'est.':>{col_w}}{'paper':>{col_w}}" for _ in scen))
        for a in AXES:
            row = f"{_GREEK[a]:<6}"
            for s in scen:
                r = report["scenarios"][s]["controllers"].get(c)
                if r is None:
                    row += f"{'':>{3 * col_w}}"
                    continue
                paper = (r.get("paper") or {}).get(a)
                row += (f"{_fmt(r['metrics']['true'][a]):>{col_w}}{_fmt(r['metrics']['estimated'][a]):>{col_w}}"
                        f"{_fmt(paper):>{col_w}}")
            lines.append(row)
    return "\n".join(lines)


#: the paper's Tables 3-4 (``--tables``): scenario → the controllers its columns need
PAPER_TABLES = {
    "nominal": ("ndi_ftsmc", "ndi_ftsmc_slnn", "cascaded_pid"),   # Table 3: MLNN vs single layer
    "case_a": ("ndi_ftsmc",),                                     # Table 4
    "case_b": ("ndi_ftsmc",),
    "case_c": ("ndi_ftsmc", "ndi_ftsmc_slnn", "cascaded_pid"),    # Table 4, vs the PID baseline
}
SETUPS = ("ground", "paper")


def _setups(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or ["ground"]:
        for part in v.split(","):
            part = part.strip()
            for n in (SETUPS if part == "both" else (part,)):
                if n not in SETUPS:
                    raise ConfigError("--setup", None, f"{n!r} unknown; one of ground, paper, both")
                if n not in out:
                    out.append(n)
    return out


def scenario_label(name: str, setup: str) -> str:
    """How a scenario is reported: its name (ground set-up), paper_<name> (the paper's set-up)."""
    return f"paper_{name}" if setup == "paper" else name


def _takeoff_summary(to: dict | None) -> str:
    if not to:
        return ""
    def f(k, unit, fmt="{:.2f}"):
        v = to.get(k)
        if v is None:
            return f"{k} —"
        return f"{fmt.format(v['mean'])} {unit} (worst {fmt.format(v['max'])}, seed {v['worst_seed']})"
    return (f"take-off (true state, {to['seeds']} seed(s), {to['timed_out']} timed out): lift-off "
            + f("liftoff_s", "s") + "; trajectory start " + f("trajectory_start_s", "s") + "; overshoot "
            + f("overshoot_m", "m", "{:.3f}") + "; peak tilt " + f("peak_tilt_deg", "deg", "{:.1f}")
            + "; peak tilt, first 5 s of the trajectory " + f("peak_tilt_first_5s_deg", "deg", "{:.1f}"))


def format_paper_tables(report: dict) -> str:
    """Tables 3 and 4 in the paper's layout, per set-up: rows axes; per controller the mean
    true-state MSE ± sd (worst seed), the mean estimated-state MSE, and the paper's number."""
    lines = []
    scen = report["scenarios"]
    for setup in SETUPS:
        for table, names in (("Table 3 (nominal)", ("nominal",)), ("Table 4", ("case_a", "case_b", "case_c"))):
            cols = []
            for n in names:
                lab = scenario_label(n, setup)
                if lab not in scen:
                    continue
                for c in scen[lab]["controllers"]:
                    cols.append((n, lab, c))
            if not cols:
                continue
            lines.append(f"-- {table}, {setup} set-up: eq. 43 MSE, true (mean ± sd over the seeds, worst) / est. "
                         "(mean) / paper")
            lines.append("| axis | " + " | ".join(f"{n} {c}" for n, _, c in cols) + " |")
            lines.append("|---" * (len(cols) + 1) + "|")
            for a in AXES:
                cells = []
                for n, lab, c in cols:
                    r = scen[lab]["controllers"][c]
                    m = r["metrics"]
                    sp = (r.get("spread") or {}).get("true", {}).get(a)
                    tv = _fmt(m["true"][a]) + (f" ± {sp['std']:.1e} ({sp['max']:.1e})" if sp and sp["std"] is not None
                                               else "")
                    paper = (r.get("paper") or {}).get(a)
                    cells.append(f"{tv} / {_fmt(m['estimated'][a])} / {_fmt(paper)}")
                lines.append(f"| {_GREEK[a]} | " + " | ".join(cells) + " |")
            for n, lab, c in cols:
                rr = scen[lab]["controllers"][c]["metrics"]["rate_rmse"].get("observer")
                sp = (scen[lab]["controllers"][c].get("spread") or {}).get("rate_rmse", {}).get("observer")
                if rr:
                    lines.append(f"  {lab} {c} rate RMSE p, q, r [rad/s]: " + ", ".join(
                        f"{rr[k]:.4f}" + (f" ± {sp[k]['std']:.4f}" if sp else "") for k in RATE_AXES))
                to = _takeoff_summary(scen[lab]["controllers"][c]["metrics"].get("takeoff"))
                if to:
                    lines.append(f"  {lab} {c} {to}")
    return "\n".join(lines)


def run(args) -> int:
    # --- validate everything before flying anything ------------------------------------
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError("--duration", None, f"must be a positive number of seconds, got {args.duration}")
    if not (math.isfinite(args.skip) and args.skip >= 0):
        raise ConfigError("--skip", None, f"must be >= 0 s, got {args.skip}")
    if args.jobs < 1:
        raise ConfigError("--jobs", None, f"must be >= 1, got {args.jobs}")
    if not 1 <= args.seeds <= 1000:
        raise ConfigError("--seeds", None, f"must be in 1..1000, got {args.seeds}")
    setups = _setups(args.setup)
    if args.tables:
        if args.scenario or args.controller:
            raise ConfigError("--tables", None, "flies the paper's scenarios and controllers: give neither "
                                                "--scenario nor --controller with it")
        names = list(PAPER_TABLES)
    else:
        if not args.scenario:
            raise ConfigError("--scenario", None, "no scenario given (or use --tables)")
        names = _scenario_names(args.scenario)
    if not names:
        raise ConfigError("--scenario", None, "no scenario given")
    base_scenarios = []
    for n in names:
        s = load_scenario(n)  # ConfigError names the file and key (or "file not found")
        if args.duration is not None:
            s = s.with_duration(args.duration)
        if args.skip >= s.duration_s:
            raise ConfigError("--skip", None, f"{args.skip} s leaves nothing of {s.name}'s {s.duration_s} s")
        base_scenarios.append(s)
    if args.tables:
        ctrl_names = list(dict.fromkeys(c for cs in PAPER_TABLES.values() for c in cs))
    else:
        ctrl_names = []
        for v in args.controller or list(registry.CONTROLLERS):
            for part in v.split(","):
                if part.strip() and part.strip() not in ctrl_names:
                    ctrl_names.append(part.strip())
    unknown = [c for c in ctrl_names if c not in registry.CONTROLLERS]
    if unknown:
        print(f"sim-bridge evaluate: unknown controller {unknown[0]!r}; known: {', '.join(registry.CONTROLLERS)}",
              file=sys.stderr)
        return EXIT_CONFIG_ERROR
    if args.gains is not None and not Path(args.gains).exists():
        from companion.config import resolve_config_path

        if not resolve_config_path(args.gains, "gains").exists():
            raise ConfigError(args.gains, None, "file not found")
    mode = OutputMode(args.output)
    vehicles = {}
    for s in base_scenarios:
        vehicles[s.name] = load_vehicle(args.vehicle if args.vehicle is not None else s.vehicle)
        for c in ctrl_names:  # construct once now: a bad gains file fails here, before any flight
            registry.make_controller(c, vehicles[s.name], args.gains, mode)

    # (label, scenario, setup, controllers): one entry per set-up and scenario
    flights_plan = []
    for setup in setups:
        for s in base_scenarios:
            if setup == "paper":
                sc = s.with_start("airborne")
            else:
                sc = s.with_start(s.start)   # the file's own start (ground unless it says airborne)
            ctrls = [c for c in ctrl_names if not args.tables or c in PAPER_TABLES[s.name]]
            flights_plan.append((scenario_label(s.name, setup), sc, ctrls))
    use_takeoff = not args.no_takeoff
    takeoff_for = {lab: (TakeoffSettings() if use_takeoff and not sc.airborne else None)
                   for lab, sc, _ in flights_plan}

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    # a scenario without random streams (no gusts, no noise: nominal) is the same flight for
    # every seed: it is flown once and reported as such
    seed_lists = {lab: ([sc.seed + k for k in range(args.seeds)] if sc.uses_seed else [sc.seed])
                  for lab, sc, _ in flights_plan}
    keep = args.save_logs or not args.no_plots
    jobs = [(lab, sc.with_seed(seed), c, vehicles[sc.name], args.gains, mode, args.skip,
             args.save_logs or (keep and seed == sc.seed), takeoff_for[lab])
            for lab, sc, ctrls in flights_plan for seed in seed_lists[lab] for c in ctrls]
    print(f"sim-bridge evaluate: {len(flights_plan)} scenario set-up(s), {len(jobs)} flights"
          + (f", {args.seeds} seeds" if args.seeds > 1 else "")
          + f", output mode {mode.value}, set-up {', '.join(setups)}"
          + (", take-off phase" if use_takeoff and "ground" in setups else "")
          + f", MSE window from the trajectory's start + {args.skip:g} s to its end", flush=True)

    if args.profile:
        import cProfile
        import pstats

        seen = set()
        for job in jobs:
            if job[2] in seen:
                continue
            seen.add(job[2])
            prof = cProfile.Profile()
            prof.enable()
            _fly(job)
            prof.disable()
            print(f"\n== profile: {job[0]} / {job[2]}")
            pstats.Stats(prof).sort_stats("tottime").print_stats(18)
        return 0

    flights: dict[tuple[str, int, str], dict] = {}
    t_start = time.perf_counter()
    # flights done / all, elapsed, ETA: on a terminal only (companion/progress.py)
    bar = Progress(len(jobs), "evaluate", unit="flights")

    def done(res):
        flights[(res["scenario"], res["seed"], res["controller"])] = res
        seed = f" seed {res['seed']}" if args.seeds > 1 else ""
        bar.write(f"  flew {res['scenario']}{seed} / {res['controller']}: {res['sim_s']:.1f} s simulated in "
                  f"{res['wall_s']:.1f} s wall ({res['sim_s'] / res['wall_s']:.1f}x real time)")
        bar.update()

    with bar:
        if args.jobs > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(max_workers=min(args.jobs, len(jobs))) as pool:
                for res in pool.map(_fly, jobs):
                    done(res)
        else:
            for job in jobs:
                done(_fly(job))

    report: dict = {
        "format": "sim-bridge evaluate metrics v2",
        "metric_definitions": {
            "true": "eq. 43 MSE of the true simulated state against the reference (honest)",
            "estimated": "eq. 43 MSE of the controller's estimate (its measurement if it has no estimator) "
                         "against the reference (the paper's metric)",
            "frames": "x, y, z in the paper's z-up frame (x east, y north, z up); phi, theta, psi ZYX [rad] "
                      "against the commanded attitude",
            "rate_rmse": "RMSE [rad/s] of the rate estimate (observer) and of the raw gyro against the true rates",
            "window": "from the trajectory's start (after the take-off phase, if any) + skip_s to its end",
            "setups": "ground: on the ground, take-off phase (companion.takeoff), then the trajectory 1 m higher; "
                      "paper (paper_<scenario>): free flight at the first point at the hover equilibrium, no ground",
        },
        "settings": {"output_mode": mode.value, "skip_s": args.skip, "duration_override_s": args.duration,
                     "vehicle": args.vehicle, "gains": args.gains, "controllers": ctrl_names, "seeds": args.seeds,
                     "setups": setups, "tables": bool(args.tables), "takeoff": use_takeoff,
                     "takeoff_settings": TakeoffSettings().as_dict() if use_takeoff else None},
        "scenarios": {},
    }
    for lab, s, ctrls in flights_plan:
        results = {}
        seeds = seed_lists[lab]
        for c in ctrls:
            own = flights[(lab, s.seed, c)]
            per_seed = {k: flights[(lab, k, c)]["metrics"] for k in seeds}
            if len(seeds) == 1:
                m, spread = own["metrics"], None
                if m.get("takeoff"):
                    m = dict(m, takeoff=aggregate_takeoff([m["takeoff"]], seeds))
            else:
                agg = aggregate_seeds(per_seed)
                m, spread = agg["mean"], agg["spread"]
            paper, label = paper_numbers(s.name, c)
            ratios = {a: (m["estimated"][a] / paper[a] if paper and m["estimated"][a] is not None
                          and math.isfinite(m["estimated"][a]) else None) for a in AXES} if paper else None
            results[c] = {"output_mode": own["output_mode"], "metrics": m, "paper": paper,
                          "paper_label": label, "ratio_estimated_to_paper": ratios, "run": own["run"]}
            if spread is not None:
                results[c]["seeds"] = seeds
                results[c]["spread"] = spread
                results[c]["per_seed"] = {str(k): per_seed[k] for k in seeds}
                results[c]["runs_per_seed"] = {str(k): flights[(lab, k, c)]["run"] for k in seeds}
            for k in seeds:
                f = flights[(lab, k, c)]
                if f["first_controller_error"]:
                    print(f"warning: {lab} seed {k}/{c}: controller raised ({f['run']['controller_errors']} "
                          f"times); first:\n{f['first_controller_error']}", file=sys.stderr)
            sdir = out_dir / lab
            if args.save_logs:
                for k in seeds:
                    suffix = "" if len(seeds) == 1 else f"_seed{k}"
                    flights[(lab, k, c)]["log"].save(sdir / f"{c}{suffix}.npz")
            if not args.no_plots:
                from companion.analysis.plots import plot_flight

                plot_flight(own["log"], sdir, c)
        if not args.no_plots and len(ctrls) > 1:
            from companion.analysis.plots import plot_comparison

            plot_comparison([flights[(lab, s.seed, c)]["log"] for c in ctrls], out_dir / lab / "comparison_tracking.png")
        report["scenarios"][lab] = {"description": s.description, "source": s.source, "seed": s.seed,
                                    "scenario": s.name, "start": s.start, "takeoff": takeoff_for[lab] is not None,
                                    "seeds": seeds, "deterministic": not s.uses_seed,
                                    "duration_s": s.duration_s, "controllers": results}
        print()
        print(format_table(lab, s.description + (" [paper set-up: airborne start, no ground]" if s.airborne else ""),
                           results))
        if not s.uses_seed and args.seeds > 1:
            print(f"-- {lab}: no random stream (no gusts, no noise): one flight stands for all {args.seeds} seeds")
        if len(seeds) > 1:
            print(format_spread(lab, seeds, results))
        for c in ctrls:
            to = _takeoff_summary(results[c]["metrics"].get("takeoff"))
            if to:
                print(f"  {c} {to}")
    if len(flights_plan) > 1:
        print("\n== summary (Table 3: nominal; Table 4: Cases A–C)")
        print(format_summary(report))
        tables = format_paper_tables(report)
        if tables:
            print("\n== the paper's tables")
            print(tables)
            (out_dir / "tables.md").write_text(tables + "\n")
    (out_dir / "metrics.json").write_text(jsonio.dumps(report, indent=2) + "\n")
    print(f"\nwrote {out_dir / 'metrics.json'}" + ("" if args.no_plots else f" and figures in {out_dir}/<scenario>/")
          + f" ({time.perf_counter() - t_start:.1f} s)")
    return 0
