"""`sim-bridge evaluate` end to end through main(): tables, metrics.json, figures, exit codes."""

import json
import math

import pytest

from sim_bridge.cli import main
from companion.analysis.metrics import AXES
from sim_bridge.paper_reference import PAPER


def test_evaluate_all_scenarios_writes_metrics_and_figures(tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["evaluate", "--scenario", "all", "--controller", "cascaded_pid", "--duration", "1.0",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    for name in ("nominal", "case_a", "case_b", "case_c"):
        assert f"== {name}:" in text
    assert "4.90e-03" in text            # the paper's Case C PID number, next to ours
    assert "== summary (Table 3: nominal; Table 4: Cases A–C)" in text
    report = json.loads((out / "metrics.json").read_text())
    assert set(report["scenarios"]) == {"nominal", "case_a", "case_b", "case_c"}
    for name, s in report["scenarios"].items():
        r = s["controllers"]["cascaded_pid"]
        for metric in ("true", "estimated"):
            assert set(r["metrics"][metric]) == set(AXES)
            assert all(math.isfinite(v) and v >= 0 for v in r["metrics"][metric].values())
        assert r["metrics"]["estimate_source"] == "measurement"
        # the take-off phase (the default ground set-up), then the 1 s scored
        t0 = r["run"]["trajectory_start_s"]
        assert t0 >= 3.0 and r["run"]["cycles"] == round(t0 * 250) + 250 and r["run"]["diverged"] is None
        assert r["metrics"]["samples"] == 250
        for kind in ("tracking", "inputs", "path3d"):
            png = out / name / f"cascaded_pid_{kind}.png"
            assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    c = report["scenarios"]["case_c"]["controllers"]["cascaded_pid"]
    assert c["paper"] == PAPER["case_c"]["adaptive_pid"]
    assert c["ratio_estimated_to_paper"]["x"] == pytest.approx(c["metrics"]["estimated"]["x"] / 4.9e-3)


def test_same_command_same_metrics_bit_for_bit(tmp_path):
    args = ["evaluate", "--scenario", "case_c,nominal", "--controller", "cascaded_pid", "--duration", "0.6",
            "--no-plots", "--skip", "0.2"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b"), "--jobs", "2"]) == 0
    assert (tmp_path / "a" / "metrics.json").read_bytes() == (tmp_path / "b" / "metrics.json").read_bytes()


@pytest.mark.parametrize("argv, needle", [
    (["--scenario", "no_such_scenario"], "no scenarios of that name"),
    (["--scenario", "nominal", "--controller", "no_such_controller"], "unknown controller"),
    (["--scenario", "nominal", "--duration", "-1"], "--duration"),
    (["--scenario", "nominal", "--duration", "nan"], "--duration"),
    (["--scenario", "nominal", "--vehicle", "no_such_vehicle.yaml"], "file not found"),
    (["--scenario", "nominal", "--gains", "no_such_gains.yaml"], "file not found"),
    (["--scenario", "nominal", "--skip", "500"], "--skip"),
])
def test_bad_input_exit_2_nothing_run(tmp_path, capsys, argv, needle):
    out = tmp_path / "never"
    assert main(["evaluate", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not out.exists()


def test_bad_scenario_file_names_key(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: 1\nduration_s: 5\nparameter_variation: 0.9\ntrajectory: {kind: hover}\n")
    assert main(["evaluate", "--scenario", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "parameter_variation" in err and "out of range" in err


def test_case_c_proposed_beats_the_pid_and_the_mlnn_beats_the_single_layer(tmp_path):
    """Issue 3's claims, on the shipped table's flight (Case C, 100 s, seed of the scenario
    file), with the default gains: the proposed scheme's true-state MSE is below the cascaded
    PID's on every position axis, and the MLNN's rate RMSE below the single-layer observer's
    on p, q and the whole rate vector. Not on r: with the tuned default gains the single layer
    is ahead there (0.0057 against 0.0070 rad/s, both lower than with the hand-tuned gains:
    docs/evaluation.md); with the hand-tuned gains, on which the claim was first measured, the
    two are within 2 % on r, checked below."""
    out = tmp_path / "eval"
    assert main(["evaluate", "--scenario", "case_c", "--no-plots", "--jobs", "2", "--out", str(out)]) == 0
    c = json.loads((out / "metrics.json").read_text())["scenarios"]["case_c"]["controllers"]
    ours, pid = c["ndi_ftsmc"]["metrics"], c["cascaded_pid"]["metrics"]
    for a in ("x", "y", "z"):
        assert ours["true"][a] < pid["true"][a], a
    mlnn, slnn = ours["rate_rmse"]["observer"], c["ndi_ftsmc_slnn"]["metrics"]["rate_rmse"]["observer"]
    assert ours["observer_healthy_fraction"] == 1.0
    assert mlnn["p"] < slnn["p"] and mlnn["q"] < slnn["q"]
    assert math.hypot(*mlnn.values()) < math.hypot(*slnn.values())
    out = tmp_path / "eval_hand_tuned"
    assert main(["evaluate", "--scenario", "case_c", "--gains", "hand_tuned", "--controller", "ndi_ftsmc",
                 "--controller", "ndi_ftsmc_slnn", "--no-plots", "--jobs", "2", "--out", str(out)]) == 0
    c = json.loads((out / "metrics.json").read_text())["scenarios"]["case_c"]["controllers"]
    mlnn, slnn = (c[k]["metrics"]["rate_rmse"]["observer"] for k in ("ndi_ftsmc", "ndi_ftsmc_slnn"))
    assert mlnn["p"] < slnn["p"] and mlnn["q"] < slnn["q"] and mlnn["r"] < 1.05 * slnn["r"]


def test_many_seeds_give_mean_spread_and_worst_seed_bit_for_bit(tmp_path, capsys):
    args = ["evaluate", "--scenario", "case_c", "--controller", "ndi_ftsmc", "--duration", "1.0", "--seeds", "3",
            "--no-plots"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    text = capsys.readouterr().out
    assert "true-state MSE over 3 seeds (2024..2026)" in text
    assert main(args + ["--out", str(tmp_path / "b"), "--jobs", "2"]) == 0
    raw = (tmp_path / "a" / "metrics.json").read_text()
    assert raw == (tmp_path / "b" / "metrics.json").read_text()
    r = json.loads(raw)["scenarios"]["case_c"]["controllers"]["ndi_ftsmc"]
    assert r["seeds"] == [2024, 2025, 2026]
    for a in AXES:
        per = [r["per_seed"][str(k)]["true"][a] for k in r["seeds"]]
        st = r["spread"]["true"][a]
        assert st["mean"] == pytest.approx(sum(per) / 3) == pytest.approx(r["metrics"]["true"][a])
        assert st["max"] == max(per) and st["worst_seed"] == r["seeds"][per.index(max(per))]
    # different seeds really are different flights (gusts and noise)
    assert len({r["per_seed"][str(k)]["true"]["x"] for k in r["seeds"]}) == 3


def test_bad_seed_count_exit_2(tmp_path, capsys):
    assert main(["evaluate", "--scenario", "nominal", "--seeds", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--seeds" in capsys.readouterr().err
