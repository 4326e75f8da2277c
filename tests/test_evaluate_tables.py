"""Issue 11: the paper's Tables 3-4 in both set-ups over 10 seeds (`sim-bridge evaluate --tables
--setup both --seeds 10`), and the claims docs/evaluation.md makes on the shipped results.

The shipped file (docs/results/paper_tables_10seeds.json) is that command's metrics.json. Two
guards: (1) the claims (who beats whom, per axis, per set-up; against the paper where the docs
say so) are asserted on it, so a regenerated file that breaks one fails; (2) two of its 100 s
flights are flown again here and must give its numbers to 1e-9 relative (tests/tolerance.py:
far above the last-digit spread across CPUs and library builds, far below any real change), so
the file cannot silently drift from what the code flies (a change to the controller, the
observer or the simulation fails here until the file is regenerated, and then (1) re-checks the
claims).
"""

import json
from pathlib import Path

import pytest

from companion import jsonio
from companion.analysis.metrics import AXES, POSITION_AXES
from sim_bridge.cli import main
from sim_bridge.evaluate import PAPER_TABLES, _fly
from sim_bridge.paper_reference import PAPER
from sim_bridge.scenario import load_scenario
from companion.takeoff import TakeoffSettings
from tolerance import assert_close_to_stored

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "docs" / "results" / "paper_tables_10seeds.json"


def _shipped() -> dict:
    return json.loads(SHIPPED.read_text())


def _true(rep, label, ctrl):
    return rep["scenarios"][label]["controllers"][ctrl]["metrics"]["true"]


def test_tables_flag_flies_the_papers_columns_in_both_setups(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["evaluate", "--tables", "--setup", "both", "--seeds", "2", "--duration", "0.5", "--no-plots",
                 "--jobs", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rep = json.loads((out / "metrics.json").read_text())
    assert set(rep["scenarios"]) == {f"{p}{n}" for p in ("", "paper_") for n in PAPER_TABLES}
    for label, s in rep["scenarios"].items():
        name = s["scenario"]
        assert list(s["controllers"]) == list(PAPER_TABLES[name])
        paper = label.startswith("paper_")
        assert s["start"] == ("airborne" if paper else "ground") and s["takeoff"] is (not paper)
        # nominal has no random stream: one flight stands for every seed
        assert s["seeds"] == ([2024] if name == "nominal" else [2024, 2025]) and s["deterministic"] is (name == "nominal")
        for c, r in s["controllers"].items():
            to = r["metrics"]["takeoff"]
            assert (to is None) is paper
            if not paper:
                assert to["liftoff_s"]["mean"] > 0 and to["trajectory_start_s"]["mean"] >= 3.0
            # the window is the trajectory only: 0.5 s = 125 cycles whatever the take-off took
            assert r["metrics"]["samples"] == 125
    assert "Table 4, paper set-up" in text and "Table 3 (nominal), ground set-up" in text
    assert "one flight stands for all 2 seeds" in text
    assert (out / "tables.md").read_text().count("| x |") == 4


@pytest.mark.parametrize("argv, needle", [
    (["--tables", "--scenario", "nominal"], "--tables"),
    (["--setup", "sky", "--scenario", "nominal"], "--setup"),
    ([], "no scenario"),
])
def test_bad_tables_or_setup_exit_2(tmp_path, capsys, argv, needle):
    assert main(["evaluate", *argv, "--out", str(tmp_path / "never")]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------------------- the shipped tables
def test_shipped_file_is_the_ten_seed_tables_of_both_setups_all_flights_healthy():
    rep = _shipped()
    st = rep["settings"]
    assert st["tables"] and st["seeds"] == 10 and st["setups"] == ["ground", "paper"] and st["takeoff"]
    assert st["skip_s"] == 0.0 and st["output_mode"] == "actuators" and st["duration_override_s"] is None
    for label, s in rep["scenarios"].items():
        assert len(s["seeds"]) == (1 if s["scenario"] == "nominal" else 10), label
        for c, r in s["controllers"].items():
            runs = r.get("runs_per_seed") or {str(s["seed"]): r["run"]}
            for seed, run in runs.items():
                assert run["diverged"] is None and run["controller_errors"] == 0, (label, c, seed)
                assert run["fallback_cycles"] == 0 and run["nonfinite_outputs"] == 0, (label, c, seed)
            if c != "cascaded_pid":
                assert r["metrics"]["observer_healthy_fraction"] == 1.0, (label, c)
            to = r["metrics"]["takeoff"]
            if not label.startswith("paper_"):
                # every take-off settled, except some of the PID's in Case C's gusts (PX4's soft
                # default gains hold ±0.2 m there): docs/evaluation.md says how many
                assert to["timed_out"] == PID_TAKEOFF_TIMEOUTS.get((label, c), 0), (label, c, to)
                assert to["liftoff_s"]["max"] < 1.5 and to["overshoot_m"]["max"] < 0.05, (label, c, to)


#: seeds (of 10) on which the proposed method's position MSE is below the PID's, where not all
SEED_WINS_OVER_PID = {("case_c", "z"): 7}

#: take-offs that did not settle within TakeoffSettings' 15 s (the trajectory then started anyway)
PID_TAKEOFF_TIMEOUTS = {("case_c", "cascaded_pid"): 3}


@pytest.mark.parametrize("setup", ["", "paper_"])
def test_shipped_claim_the_proposed_beats_the_pid_on_every_position_axis(setup):
    """Case C (Table 4's comparison) and nominal, mean over the seeds and on every seed."""
    rep = _shipped()
    for name in ("case_c", "nominal"):
        label = setup + name
        ours, pid = _true(rep, label, "ndi_ftsmc"), _true(rep, label, "cascaded_pid")
        for a in POSITION_AXES:
            assert ours[a] < pid[a], (label, a, ours[a], pid[a])
        r_ours = rep["scenarios"][label]["controllers"]["ndi_ftsmc"]
        r_pid = rep["scenarios"][label]["controllers"]["cascaded_pid"]
        if "per_seed" in r_ours:
            for a in POSITION_AXES:
                wins = sum(r_ours["per_seed"][k]["true"][a] < r_pid["per_seed"][k]["true"][a] for k in r_ours["per_seed"])
                # on every seed, but z in the ground set-up's Case C: 7 of 10 (the PID's z is
                # 1.19e-4 ± 2.8e-5, ours 1.05e-4 ± 6.8e-6 with the tuned default's softer
                # vertical loop; seed 2033: 7.8e-5 against 1.04e-4)
                assert wins == SEED_WINS_OVER_PID.get((label, a), 10), (label, a, wins)


#: where the PID is ahead (its attitude rows: PX4's inner loops follow its own, gentler
#: commanded attitude closely; docs/evaluation.md) — asserted so that a change shows
PID_AHEAD = {"case_c": {"phi"}, "paper_case_c": {"phi"}, "nominal": {"phi", "psi"},
             "paper_nominal": {"phi", "psi"}}


def test_shipped_claim_the_attitude_rows_against_the_pid_as_documented():
    rep = _shipped()
    for label, ahead in PID_AHEAD.items():
        ours, pid = _true(rep, label, "ndi_ftsmc"), _true(rep, label, "cascaded_pid")
        for a in ("phi", "theta", "psi"):
            assert (pid[a] < ours[a]) == (a in ahead), (label, a, ours[a], pid[a])


#: the observer's rate RMSE in Case C, MLNN against the single layer (default gains), per set-up
#: and axis: "ahead" by more than the seeds' spread and on every seed, "ahead_within_spread"
#: (mean ahead, less than a standard deviation: seeds ahead), "behind" on every seed
MLNN_VS_SLNN = {
    "case_c": {"p": ("ahead", 10), "q": ("ahead", 10), "r": ("behind", 0)},
    "paper_case_c": {"p": ("ahead", 10), "q": ("ahead_within_spread", 9), "r": ("behind", 0)},
}


def test_shipped_claim_mlnn_against_the_single_layer_observer():
    """The observer's rate RMSE in Case C: the MLNN ahead on p (by more than the spread over
    the seeds, on every seed) and q, behind on r, as docs/evaluation.md says (with the tuned
    default gains; with the hand-tuned ones r was tied: tests/test_evaluate.py)."""
    rep = _shipped()
    for label, axes in MLNN_VS_SLNN.items():
        c = rep["scenarios"][label]["controllers"]
        m, s = c["ndi_ftsmc"], c["ndi_ftsmc_slnn"]
        for k, (how, seeds_ahead) in axes.items():
            mm, ss = m["metrics"]["rate_rmse"]["observer"][k], s["metrics"]["rate_rmse"]["observer"][k]
            sd = max(m["spread"]["rate_rmse"]["observer"][k]["std"], s["spread"]["rate_rmse"]["observer"][k]["std"])
            ahead = sum(m["per_seed"][q]["rate_rmse"]["observer"][k] < s["per_seed"][q]["rate_rmse"]["observer"][k]
                        for q in m["per_seed"])
            assert ahead == seeds_ahead, (label, k, ahead)
            if how == "ahead":
                assert ss - mm > sd, (label, k, mm, ss, sd)
            elif how == "ahead_within_spread":
                assert 0.0 < ss - mm <= sd, (label, k, mm, ss, sd)
            else:
                assert mm - ss > sd, (label, k, mm, ss, sd)


def test_shipped_claim_against_the_papers_numbers():
    """Issue 11's goal, per axis, in the honest (true-state) metric, mean over the seeds: in
    the paper's set-up at or below a third of the paper's figure for the proposed method, in
    the ground set-up at or below it. Where it holds is asserted exactly; docs/evaluation.md
    "Against the goal" says by how much and why it does not elsewhere."""
    rep = _shipped()
    met = {}
    for label, s in rep["scenarios"].items():
        ours = _true(rep, label, "ndi_ftsmc")
        paper = PAPER[s["scenario"]]["proposed"]
        k = 1.0 / 3.0 if label.startswith("paper_") else 1.0
        met[label] = {a for a in AXES if ours[a] <= k * paper[a]}
    assert met == GOAL_MET


#: where the goal is met (from the shipped tables; the rest is in docs/evaluation.md)
GOAL_MET = {
    "paper_nominal": {"y", "z", "theta", "psi"},
    "paper_case_a": {"y", "theta", "psi"},
    "paper_case_b": {"y", "theta", "psi"},
    "paper_case_c": {"y", "theta", "psi"},
    "nominal": {"y", "z", "theta", "psi"},
    "case_a": {"y", "theta", "psi"},
    "case_b": {"y", "theta", "psi"},
    "case_c": {"y", "z", "phi", "theta", "psi"},
}


def test_shipped_claim_without_the_start_transient_x_and_phi_are_below_the_paper():
    """The measured reason for most misses: without the trajectory's first 10 s (its 1.26 m/s
    start from rest) x and φ are below the paper's figure in every case and set-up, and z in
    Cases A-C is at the noise floor of the paper's z noise, ~1e-4 m², in both set-ups: the
    ground set-up's whole-trajectory z is that floor, the paper set-up's has a start transient
    on top (the tuned default's softer vertical loop: 1.4-1.8e-4 whole)."""
    rep = _shipped()
    for label, s in rep["scenarios"].items():
        m = rep["scenarios"][label]["controllers"]["ndi_ftsmc"]["metrics"]
        paper = PAPER[s["scenario"]]["proposed"]
        for a in ("x", "phi"):
            assert m["after_10s"]["true"][a] < paper[a] < m["true"][a] or m["true"][a] <= paper[a], (label, a)
            assert m["after_10s"]["true"][a] < 0.5 * paper[a], (label, a)
        if s["scenario"] != "nominal":
            assert m["after_10s"]["true"]["z"] == pytest.approx(1.0e-4, rel=0.3), label
            assert m["after_10s"]["true"]["z"] <= m["true"]["z"] < 2e-4, label
            if not label.startswith("paper_"):
                assert m["after_10s"]["true"]["z"] == pytest.approx(m["true"]["z"], rel=0.05), label


# ---------------------------------------------------------------------------- the file is the code's
@pytest.mark.parametrize("label, name, ctrl, airborne", [
    ("paper_case_c", "case_c", "ndi_ftsmc", True),
    ("case_c", "case_c", "cascaded_pid", False),
])
def test_two_shipped_flights_are_what_the_code_flies(label, name, ctrl, airborne):
    # The file was flown with the numpy reference observer of that time (since removed, issue
    # 21); the observer's kernel gives its numbers to ~1e-15 per step, which over a 100 s
    # closed-loop flight moves these metrics in their last bits (measured 2026-12-17: up to
    # 4e-13 relative), far inside REL_STORED.
    rep = _shipped()
    s = load_scenario(name)
    sc = s.with_start("airborne") if airborne else s
    v = sc.nominal_vehicle()
    res = _fly((label, sc, ctrl, v, None, rep["settings"]["output_mode"], 0.0, False,
                None if airborne else TakeoffSettings()))
    r = rep["scenarios"][label]["controllers"][ctrl]
    shipped = r["per_seed"][str(s.seed)] if "per_seed" in r else r["metrics"]
    got = json.loads(jsonio.dumps(res["metrics"]))
    for metric in ("true", "estimated", "rate_rmse", "takeoff"):
        assert_close_to_stored(got[metric], shipped[metric], path=metric)
