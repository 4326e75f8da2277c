"""Tuning trials per minute: `sim-bridge tune` on a space file, with 1 and 2 workers, each
trial's flights by the runner (one at a time) and on the batched simulator.

    .venv/bin/python benchmarks/tuning_rate.py [--space configs/tuning/default.yaml] [--budget 120]
                                               [--workers 1 2] [--simulators runner batch]

Each configuration is a fresh study in a temporary directory, run as a user runs it
(`sim-bridge tune ... --timeout BUDGET --no-compare --no-progress`, a process of its own), and
counted from its storage: finished trials (complete or pruned) per minute of the whole command's
wall time (start-up, the base flights of a relative objective, the last batch or trial that runs
past the budget included). The space's own flights (scenarios, seeds, take-off, duration) are
flown; the runner configuration takes the same space with ``flights.simulator: runner`` and
``objective.relative_to_base`` as the file says. Prints the machine and its load with each figure.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_util import cpu_model  # noqa: E402


def finished_trials(db: Path, study: str) -> int:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    s = optuna.load_study(study_name=study, storage=f"sqlite:///{db}")
    return sum(t.state.name in ("COMPLETE", "PRUNED") for t in s.trials)


def run(space_file: Path, simulator: str, workers: int, budget_s: float, tmp: Path) -> dict:
    d = yaml.safe_load(space_file.read_text())
    d["flights"]["simulator"] = simulator
    d["study"]["trials"] = 100000
    space = tmp / f"{simulator}_{workers}.yaml"
    space.write_text(yaml.safe_dump(d, sort_keys=False))
    out = tmp / f"out_{simulator}_{workers}"
    cmd = [sys.executable, "-m", "sim_bridge.cli", "tune", "--space", str(space), "--out", str(out),
           "--workers", str(workers), "--timeout", str(budget_s), "--no-compare", "--no-progress",
           "--study", "rate"]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    n = finished_trials(out / "study.db", "rate")
    return {"simulator": simulator, "workers": workers, "trials": n, "wall_s": wall,
            "per_min": 60.0 * n / wall, "load": (load0, os.getloadavg()[0])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--space", default=str(ROOT / "configs" / "tuning" / "default.yaml"))
    ap.add_argument("--budget", type=float, default=120.0, help="optimisation time-out of each run [s]")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--simulators", nargs="+", default=["runner", "batch"], choices=["runner", "batch"])
    args = ap.parse_args(argv)
    space = Path(args.space)
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs; space {space} ({args.budget:g} s budget per run)")
    rows = []
    with tempfile.TemporaryDirectory(prefix="tuning-rate-") as tmp:
        for sim in args.simulators:
            for w in args.workers:
                r = run(space, sim, w, args.budget, Path(tmp))
                rows.append(r)
                print(f"{sim:6s} {w} worker(s): {r['trials']:4d} trials in {r['wall_s']:6.1f} s = "
                      f"{r['per_min']:6.1f} trials/min (load average {r['load'][0]:.1f} -> {r['load'][1]:.1f})",
                      flush=True)
    base = {(r["workers"]): r["per_min"] for r in rows if r["simulator"] == "runner"}
    for r in rows:
        if r["simulator"] == "batch" and base.get(r["workers"]):
            print(f"batch / runner with {r['workers']} worker(s): {r['per_min'] / base[r['workers']]:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
