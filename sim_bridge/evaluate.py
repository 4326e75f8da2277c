"""``sim-bridge evaluate``: fly controllers through scenarios in-process and score them.

    sim-bridge evaluate --scenario all [--controller NAME ...] [--vehicle PATH] [--gains PATH]
                        [--output attitude|rates|actuators] [--duration S] [--skip S]
                        [--seeds N] [--jobs N] [--save-logs] [--no-plots] --out DIR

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
from companion.vehicle import load_vehicle

from companion.control import registry
from companion.analysis.metrics import AXES, RATE_AXES, mse_table
from .paper_reference import paper_numbers
from .runner import run_closed_loop
from .scenario import PAPER_SCENARIOS, load_scenario

_GREEK = {"x": "x", "y": "y", "z": "z", "phi": "φ", "theta": "θ", "psi": "ψ"}


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="fly controllers through scenarios in-process; print and save the MSE tables",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", action="append", required=True,
                   help="scenario name or path, comma-separated or repeated; 'all' = nominal,case_a,case_b,case_c")
    p.add_argument("--controller", action="append", default=None,
                   help="registered controller (repeatable); default: all of " + ", ".join(registry.CONTROLLERS))
    p.add_argument("--vehicle", default=None, help="nominal vehicle file (default: the scenario's)")
    p.add_argument("--gains", default=None, help="gains file for the controllers that take one (configs/gains/)")
    p.add_argument("--output", default="actuators", choices=[m.value for m in OutputMode],
                   help="what the controllers send to the emulated PX4 (default actuators)")
    p.add_argument("--duration", type=float, default=None, help="override each scenario's duration [s]")
    p.add_argument("--skip", type=float, default=0.0,
                   help="leave the first SKIP seconds out of the MSE (default 0: the whole flight)")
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


_RUN_META_KEYS = ("seed", "duration_s", "cycles", "control_rate_hz", "physics_rate_hz", "inner_rate_hz", "integrator",
                  "parameter_variation", "nonfinite_outputs", "controller_errors", "fallback_cycles",
                  "px4_rejected_setpoints", "diverged")


def _fly(job: tuple) -> dict:
    """One flight, scored where it flew (top level so a process pool can run it); the log
    itself comes back only when it is needed (figures, --save-logs), so many seeds do not
    hold every flight in memory."""
    scenario, ctrl_name, vehicle, gains, mode, skip_s, keep_log = job
    controller = registry.make_controller(ctrl_name, vehicle, gains, mode)
    t0 = time.perf_counter()
    log = run_closed_loop(scenario, controller, vehicle)
    wall = time.perf_counter() - t0
    return {"scenario": scenario.name, "seed": scenario.seed, "controller": ctrl_name,
            "metrics": mse_table(log, skip_s), "run": {k: log.meta.get(k) for k in _RUN_META_KEYS},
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
    return {"mean": mean, "spread": spread}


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
    names = _scenario_names(args.scenario)
    if not names:
        raise ConfigError("--scenario", None, "no scenario given")
    scenarios = []
    for n in names:
        s = load_scenario(n)  # ConfigError names the file and key (or "file not found")
        if args.duration is not None:
            s = s.with_duration(args.duration)
        if args.skip >= s.duration_s:
            raise ConfigError("--skip", None, f"{args.skip} s leaves nothing of {s.name}'s {s.duration_s} s")
        scenarios.append(s)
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
    for s in scenarios:
        vehicles[s.name] = load_vehicle(args.vehicle if args.vehicle is not None else s.vehicle)
        for c in ctrl_names:  # construct once now: a bad gains file fails here, before any flight
            registry.make_controller(c, vehicles[s.name], args.gains, mode)

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_lists = {s.name: [s.seed + k for k in range(args.seeds)] for s in scenarios}
    keep = args.save_logs or not args.no_plots
    jobs = [(s.with_seed(seed), c, vehicles[s.name], args.gains, mode, args.skip,
             args.save_logs or (keep and seed == s.seed))
            for s in scenarios for seed in seed_lists[s.name] for c in ctrl_names]
    print(f"sim-bridge evaluate: {len(scenarios)} scenario(s) × {len(ctrl_names)} controller(s)"
          + (f" × {args.seeds} seeds" if args.seeds > 1 else "")
          + f", output mode {mode.value}, MSE window from {args.skip:g} s to the end", flush=True)

    flights: dict[tuple[str, int, str], dict] = {}
    t_start = time.perf_counter()

    def done(res):
        flights[(res["scenario"], res["seed"], res["controller"])] = res
        seed = f" seed {res['seed']}" if args.seeds > 1 else ""
        print(f"  flew {res['scenario']}{seed} / {res['controller']}: {res['sim_s']:.1f} s simulated in "
              f"{res['wall_s']:.1f} s wall ({res['sim_s'] / res['wall_s']:.1f}x real time)", flush=True)

    if args.jobs > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=min(args.jobs, len(jobs))) as pool:
            for res in pool.map(_fly, jobs):
                done(res)
    else:
        for job in jobs:
            done(_fly(job))

    report: dict = {
        "format": "sim-bridge evaluate metrics v1",
        "metric_definitions": {
            "true": "eq. 43 MSE of the true simulated state against the reference (honest)",
            "estimated": "eq. 43 MSE of the controller's estimate (its measurement if it has no estimator) "
                         "against the reference (the paper's metric)",
            "frames": "x, y, z in the paper's z-up frame (x east, y north, z up); phi, theta, psi ZYX [rad] "
                      "against the commanded attitude",
            "rate_rmse": "RMSE [rad/s] of the rate estimate (observer) and of the raw gyro against the true rates",
        },
        "settings": {"output_mode": mode.value, "skip_s": args.skip, "duration_override_s": args.duration,
                     "vehicle": args.vehicle, "gains": args.gains, "controllers": ctrl_names, "seeds": args.seeds},
        "scenarios": {},
    }
    for s in scenarios:
        results = {}
        seeds = seed_lists[s.name]
        for c in ctrl_names:
            own = flights[(s.name, s.seed, c)]
            per_seed = {k: flights[(s.name, k, c)]["metrics"] for k in seeds}
            if len(seeds) == 1:
                m, spread = own["metrics"], None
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
                results[c]["runs_per_seed"] = {str(k): flights[(s.name, k, c)]["run"] for k in seeds}
            for k in seeds:
                f = flights[(s.name, k, c)]
                if f["first_controller_error"]:
                    print(f"warning: {s.name} seed {k}/{c}: controller raised ({f['run']['controller_errors']} "
                          f"times); first:\n{f['first_controller_error']}", file=sys.stderr)
            sdir = out_dir / s.name
            if args.save_logs:
                for k in seeds:
                    suffix = "" if len(seeds) == 1 else f"_seed{k}"
                    flights[(s.name, k, c)]["log"].save(sdir / f"{c}{suffix}.npz")
            if not args.no_plots:
                from companion.analysis.plots import plot_flight

                plot_flight(own["log"], sdir, c)
        if not args.no_plots and len(ctrl_names) > 1:
            from companion.analysis.plots import plot_comparison

            plot_comparison([flights[(s.name, s.seed, c)]["log"] for c in ctrl_names],
                            out_dir / s.name / "comparison_tracking.png")
        report["scenarios"][s.name] = {"description": s.description, "source": s.source, "seed": s.seed,
                                       "seeds": seeds, "duration_s": s.duration_s, "controllers": results}
        print()
        print(format_table(s.name, s.description, results))
        if len(seeds) > 1:
            print(format_spread(s.name, seeds, results))
    if len(scenarios) > 1:
        print("\n== summary (Table 3: nominal; Table 4: Cases A–C)")
        print(format_summary(report))
    (out_dir / "metrics.json").write_text(jsonio.dumps(report, indent=2) + "\n")
    print(f"\nwrote {out_dir / 'metrics.json'}" + ("" if args.no_plots else f" and figures in {out_dir}/<scenario>/")
          + f" ({time.perf_counter() - t_start:.1f} s)")
    return 0

