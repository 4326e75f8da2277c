"""The markdown tables of docs/evaluation.md ("Tables 3 and 4 over 10 seeds") from the
metrics.json of ``sim-bridge evaluate --tables --setup both --seeds 10``:

    .venv/bin/python benchmarks/paper_tables_doc.py docs/results/paper_tables_10seeds.json

Prints, per set-up, Table 3 and Table 4 (true-state MSE mean ± sd and worst seed, the
estimated-state mean, the paper's number), the observer's rate RMSE, the take-off, the same
MSE without the trajectory's first 10 s, and the goal check (ours / paper per axis).
"""

from __future__ import annotations

import json
import sys

from sim_bridge.paper_reference import PAPER

AXES = ("x", "y", "z", "phi", "theta", "psi")
G = {"x": "x", "y": "y", "z": "z", "phi": "φ", "theta": "θ", "psi": "ψ"}
SETUPS = (("paper", "paper_", "the paper's set-up (airborne at the first point, hover equilibrium, no ground)"),
          ("ground", "", "the ground set-up (on the ground, take-off phase, then the trajectory 1 m up)"))


def e(v):
    return "—" if v is None else f"{v:.2e}"


def cell(r, a, sd=True):
    m = r["metrics"]["true"][a]
    s = (r.get("spread") or {}).get("true", {}).get(a)
    if sd and s and s["std"] is not None:
        return f"{m:.2e} ± {s['std']:.1e} ({s['max']:.1e})"
    return e(m)


def main(path: str) -> int:
    rep = json.loads(open(path).read())
    sc = rep["scenarios"]
    for setup, pre, title in SETUPS:
        if pre + "nominal" not in sc:
            continue
        print(f"\n#### {title.capitalize()}\n")
        n = sc[pre + "nominal"]["controllers"]
        print("Table 3, nominal (deterministic: one flight per controller). True MSE / est. MSE; paper (est.):\n")
        print("| axis | MLNN + NDI-FTSMC true / est. | paper | single layer true / est. | paper | cascaded PID true |")
        print("|---|---|---|---|---|---|")
        for a in AXES:
            print(f"| {G[a]} | {e(n['ndi_ftsmc']['metrics']['true'][a])} / {e(n['ndi_ftsmc']['metrics']['estimated'][a])}"
                  f" | {e(PAPER['nominal']['proposed'][a])} | {e(n['ndi_ftsmc_slnn']['metrics']['true'][a])} / "
                  f"{e(n['ndi_ftsmc_slnn']['metrics']['estimated'][a])} | {e(PAPER['nominal']['single_layer_nn'][a])} | "
                  f"{e(n['cascaded_pid']['metrics']['true'][a])} |")
        print("\nTable 4, the proposed method (true MSE mean ± sd (worst seed) over 10 seeds; est. = mean of "
              "the paper's metric):\n")
        print("| axis | Case A true | est. | paper | Case B true | est. | paper | Case C true | est. | paper |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for a in AXES:
            row = [G[a]]
            for case in ("case_a", "case_b", "case_c"):
                r = sc[pre + case]["controllers"]["ndi_ftsmc"]
                row += [cell(r, a), e(r["metrics"]["estimated"][a]), e(PAPER[case]["proposed"][a])]
            print("| " + " | ".join(row) + " |")
        c = sc[pre + "case_c"]["controllers"]
        print("\nTable 4, Case C against the baselines (true MSE mean ± sd (worst seed); est. mean):\n")
        print("| axis | MLNN + NDI-FTSMC | single-layer observer | cascaded PID (PX4 defaults) true / est. | "
              "paper: proposed | paper: adaptive PID [44] |")
        print("|---|---|---|---|---|---|")
        for a in AXES:
            print(f"| {G[a]} | {cell(c['ndi_ftsmc'], a)} | {cell(c['ndi_ftsmc_slnn'], a)} | "
                  f"{cell(c['cascaded_pid'], a)} / {e(c['cascaded_pid']['metrics']['estimated'][a])} | "
                  f"{e(PAPER['case_c']['proposed'][a])} | {e(PAPER['case_c']['adaptive_pid'][a])} |")
        print("\nObserver rate RMSE p, q, r [rad/s] (mean ± sd over the seeds):\n")
        print("| scenario | MLNN | single layer |")
        print("|---|---|---|")
        for case in ("nominal", "case_a", "case_b", "case_c"):
            cc = sc[pre + case]["controllers"]
            cells = []
            for ctrl in ("ndi_ftsmc", "ndi_ftsmc_slnn"):
                if ctrl not in cc:
                    cells.append("—")
                    continue
                rr = cc[ctrl]["metrics"]["rate_rmse"]["observer"]
                sp = (cc[ctrl].get("spread") or {}).get("rate_rmse", {}).get("observer")
                cells.append(", ".join(f"{rr[k]:.4f}" + (f" ± {sp[k]['std']:.4f}" if sp else "") for k in "pqr"))
            print(f"| {case} | " + " | ".join(cells) + " |")
        if setup == "ground":
            print("\nTake-off (true state; mean, worst over the seeds):\n")
            print("| scenario / controller | lift-off [s] | trajectory start [s] | not settled | overshoot [m] | "
                  "peak tilt, take-off [°] | peak tilt, first 5 s of the trajectory [°] |")
            print("|---|---|---|---|---|---|---|")
            for case in ("nominal", "case_a", "case_b", "case_c"):
                for ctrl, r in sc[case]["controllers"].items():
                    t = r["metrics"]["takeoff"]

                    def f(k, fmt):
                        v = t[k]
                        return f"{fmt.format(v['mean'])} ({fmt.format(v['max'])})"
                    print(f"| {case} {ctrl} | {f('liftoff_s', '{:.2f}')} | {f('trajectory_start_s', '{:.2f}')} | "
                          f"{t['timed_out']}/{t['seeds']} | {f('overshoot_m', '{:.3f}')} | {f('peak_tilt_deg', '{:.1f}')} | "
                          f"{f('peak_tilt_first_5s_deg', '{:.1f}')} |")
        print("\nWithout the trajectory's first 10 s (true MSE, mean over the seeds; the same flights):\n")
        print("| axis | nominal | Case A | Case B | Case C | Case C, cascaded PID |")
        print("|---|---|---|---|---|---|")
        for a in AXES:
            row = [G[a]]
            for case in ("nominal", "case_a", "case_b", "case_c"):
                row.append(e(sc[pre + case]["controllers"]["ndi_ftsmc"]["metrics"]["after_10s"]["true"][a]))
            row.append(e(sc[pre + "case_c"]["controllers"]["cascaded_pid"]["metrics"]["after_10s"]["true"][a]))
            print("| " + " | ".join(row) + " |")
        lim = 1.0 / 3.0 if setup == "paper" else 1.0
        print(f"\nGoal check: ours (true, mean) / paper's proposed, per axis; target ≤ {lim:.2g} "
              f"(bold: missed). Whole trajectory | without its first 10 s:\n")
        print("| axis | nominal | Case A | Case B | Case C |")
        print("|---|---|---|---|---|")
        for a in AXES:
            row = [G[a]]
            for case in ("nominal", "case_a", "case_b", "case_c"):
                m = sc[pre + case]["controllers"]["ndi_ftsmc"]["metrics"]
                p = PAPER[case]["proposed"][a]
                r1, r2 = m["true"][a] / p, m["after_10s"]["true"][a] / p
                row.append(" \\| ".join((f"**{r:.3g}**" if r > lim else f"{r:.3g}") for r in (r1, r2)))
            print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "docs/results/paper_tables_10seeds.json"))
