"""sim-bridge px4-matrix's table from its sessions' folders (no PX4: the folders are written here
as px4-session writes them; the flights themselves are flown by tests/test_px4_hil.py)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from sim_bridge import px4_matrix as pm


def _session(root, cell, mse, trips=None, est=None, end="landed and disarmed"):
    d = root / cell.name
    fd = d / ("px4_position" if cell.flight == "px4-position" else "companion")
    fd.mkdir(parents=True)
    if mse is not None:
        axes = dict(zip(("x", "y", "z"), mse), phi=1e-4, theta=1e-4, psi=1e-4)
        (fd / "metrics.json").write_text(json.dumps({"mse": {"true": axes, "window_s": [0.0, 10.0]},
                                                     "mse_from": {"true": axes}}))
    (fd / "summary.json").write_text(json.dumps({"safety_trips": trips or {}, "end_reason": end}))
    if est is not None:
        (d / "px4_estimate.json").write_text(json.dumps({
            "position_m": {"rms": {"x": est[0], "y": est[1], "z": est[2]}},
            "attitude_deg": {"rms": {"heading": est[3], "roll": 0.1, "pitch": 0.1}}}))
    return d


def test_table_means_worst_seed_trips_ratios_and_failed_cells_kept(tmp_path):
    cells = {}
    for seed, (xr, xp) in {1: (1e-3, 1e-2), 2: (3e-3, 3e-2)}.items():
        for flight, x in (("rates", xr), ("px4-position", xp)):
            c = pm.Cell("case_c", seed, flight)
            cells[c] = _session(tmp_path, c, (x, x / 10, x / 100), est=(0.3, 0.4, 0.0, 2.0))
    tripped = pm.Cell("case_c", 3, "rates")
    _session(tmp_path, tripped, (5e-3, 5e-4, 5e-5), trips={"tilt": 1}, end="safety: tilt")
    lost = pm.Cell("case_c", 3, "px4-position")
    _session(tmp_path, lost, None)
    results = [pm.read_cell(c, d, 0, 1.0) for c, d in cells.items()]
    results += [pm.read_cell(tripped, tmp_path / tripped.name, 3, 1.0),
                pm.read_cell(lost, tmp_path / lost.name, 1, 1.0)]
    table = pm.summarize(results)["case_c"]
    rates = table["rates"]
    x = rates["mse_true"]["x"]
    assert x["n"] == 3 and x["mean"] == pytest.approx(3e-3, rel=1e-12)
    assert x["sd"] == pytest.approx(2e-3, rel=1e-12) and x["worst"] == 5e-3 and x["worst_seed"] == 3
    assert rates["trips"] == 1 and rates["trip_cells"] == [{"seed": 3, "trips": {"tilt": 1}}]
    # stock PX4's lost flight is in the table as failed, not dropped, and not in its mean
    pos = table["px4-position"]
    assert pos["cells"] == 3 and pos["scored"] == 2 and len(pos["failed"]) == 1
    assert pos["mse_true"]["x"]["mean"] == pytest.approx(2e-2, rel=1e-12)
    assert rates["ratio_to_px4"]["x"] == pytest.approx(3e-3 / 2e-2, rel=1e-12)
    assert rates["px4_position_rms_m"]["mean"] == pytest.approx(0.5, rel=1e-12)
    assert rates["px4_heading_rms_deg"]["mean"] == pytest.approx(2.0, rel=1e-12)
    md = pm.markdown(pm.summarize(results), {"command": "c", "date": "d", "seeds": [1, 2, 3]})
    assert "| case_c | rates | 3.00e-03 ± 2.0e-03 (5.0e-03)" in md and "| 1 | 0/3 |" in md
    assert "| case_c | px4-position |" in md and "| 0 | 1/3 |" in md


def test_session_command_per_flight():
    c = pm.session_command(pm.Cell("case_b", 7, "attitude"), Path("/o"), 20.0, ["--gains", "g"])
    assert c[c.index("--scenario") + 1] == "case_b" and c[c.index("--seed") + 1] == "7"
    assert c[c.index("--output") + 1] == "attitude" and c[c.index("--duration") + 1] == "20" and c[-2:] == ["--gains", "g"]
    p = pm.session_command(pm.Cell("nominal", 1, "px4-position"), Path("/o"), None, [])
    assert p[p.index("--flight") + 1] == "px4-position" and "--output" not in p and "--duration" not in p


def test_bad_arguments_are_refused_naming_them(capsys):
    parser = argparse.ArgumentParser()
    pm.register(parser.add_subparsers())
    args = parser.parse_args(["px4-matrix", "--flights", "rates,thrust"])
    assert args.func(args) == 2
    assert "--flights: thrust not of rates, attitude, thrust_torque, px4-position" in capsys.readouterr().err


def test_a_session_that_tripped_before_the_trajectory_is_kept_as_failed_not_a_crash(tmp_path):
    # px4-session writes "mse": {} when no cycle reached the trajectory (a lift-off trip): the
    # cell is not scored, its trip counted (read_cell raised KeyError 'true' on it, 2026-12-24)
    c = pm.Cell("case_b", 4002, "rates")
    d = _session(tmp_path, c, None, trips={"tilt": 1}, end="safety: tilt 45.2 deg beyond the limit 45 deg")
    (d / "companion" / "metrics.json").write_text(json.dumps({"mse": {}}))
    r = pm.read_cell(c, d, 0, 1.0)
    assert not r.scored and r.safety_trips == {"tilt": 1} and "no scored flight" in r.error
    row = pm.summarize([r])["case_b"]["rates"]
    assert row["trips"] == 1 and row["scored"] == 0 and len(row["failed"]) == 1


def _fake_sessions(monkeypatch, flown: list, fail: set = frozenset(), stop_at: str | None = None):
    """run_cell as a session that writes its folder (scored unless its name is in ``fail``)."""
    def run_cell(cell, out_dir, duration_s, session_args, timeout_s):
        if cell.name == stop_at:
            raise KeyboardInterrupt
        flown.append(cell.name)
        _session(out_dir.parent, cell, None if cell.name in fail else (1e-3, 1e-4, 1e-5))
        r = pm.read_cell(cell, out_dir, 1 if cell.name in fail else 0, 2.0)
        if cell.name in fail:
            r.error = f"px4-session exit 1: {cell.name} failed"
        return r
    monkeypatch.setattr(pm, "run_cell", run_cell)


def test_resume_flies_only_the_failed_cells_and_keeps_their_earlier_attempt(tmp_path, monkeypatch):
    flown: list = []
    ok, bad = pm.Cell("case_c", 1, "rates"), pm.Cell("case_c", 2, "rates")
    _fake_sessions(monkeypatch, flown, fail={bad.name})
    pm.run_matrix(tmp_path, ["case_c"], [1, 2], ["rates"], 10.0, [], 60.0)
    assert flown == [ok.name, bad.name]
    flown.clear()
    _fake_sessions(monkeypatch, flown)
    doc = pm.run_matrix(tmp_path, ["case_c"], [1, 2], ["rates"], 10.0, [], 60.0, resume=True)
    assert flown == [bad.name]                                  # the good cell is read, not flown
    assert (tmp_path / f"{bad.name}.attempt1" / "companion" / "summary.json").exists()
    cells = {(c["seed"]): c for c in doc["cells"]}
    assert cells[1]["error"] is None and cells[1]["earlier_attempts"] == []
    assert cells[2]["error"] is None and cells[2]["earlier_attempts"] == [f"px4-session exit 1: {bad.name} failed"]
    row = doc["table"]["case_c"]["rates"]
    assert row["scored"] == 2 and not row["failed"] and row["reflown"] == [
        {"seed": 2, "earlier_errors": [f"px4-session exit 1: {bad.name} failed"]}]
    assert "| 0 | 0/2 (1 re-flown) |" in (tmp_path / "matrix.md").read_text()
    # a second resume flies nothing and keeps the count
    flown.clear()
    doc = pm.run_matrix(tmp_path, ["case_c"], [1, 2], ["rates"], 10.0, [], 60.0, resume=True)
    assert flown == [] and len(doc["table"]["case_c"]["rates"]["reflown"]) == 1


def test_an_interrupted_matrix_keeps_what_it_flew_and_resume_goes_on(tmp_path, monkeypatch):
    flown: list = []
    first, second = pm.Cell("nominal", 1, "rates"), pm.Cell("nominal", 1, "attitude")
    _fake_sessions(monkeypatch, flown, stop_at=second.name)
    with pytest.raises(KeyboardInterrupt):
        pm.run_matrix(tmp_path, ["nominal"], [1], ["rates", "attitude"], None, [], 60.0)
    doc = json.loads((tmp_path / "matrix.json").read_text())
    assert [c["flight"] for c in doc["cells"]] == ["rates"]
    flown.clear()
    _fake_sessions(monkeypatch, flown)
    doc = pm.run_matrix(tmp_path, ["nominal"], [1], ["attitude"], None, [], 60.0, resume=True)
    assert flown == [second.name]
    # the cell outside this selection stays in the matrix
    assert sorted(c["flight"] for c in doc["cells"]) == ["attitude", "rates"]


def test_an_interrupted_resume_keeps_the_earlier_cells_it_had_not_reached(tmp_path, monkeypatch):
    flown: list = []
    cells = [pm.Cell("case_b", s, "rates") for s in (1, 2, 3)]
    _fake_sessions(monkeypatch, flown, fail={cells[0].name, cells[1].name})
    pm.run_matrix(tmp_path, ["case_b"], [1, 2, 3], ["rates"], None, [], 60.0)
    flown.clear()
    _fake_sessions(monkeypatch, flown, stop_at=cells[1].name)      # re-flies seed 1, stopped at 2
    with pytest.raises(KeyboardInterrupt):
        pm.run_matrix(tmp_path, ["case_b"], [1, 2, 3], ["rates"], None, [], 60.0, resume=True)
    doc = json.loads((tmp_path / "matrix.json").read_text())
    by_seed = {c["seed"]: c for c in doc["cells"]}
    assert sorted(by_seed) == [1, 2, 3]
    assert by_seed[1]["error"] is None and len(by_seed[1]["earlier_attempts"]) == 1
    assert by_seed[2]["error"] and by_seed[3]["error"] is None     # as they were
    flown.clear()
    _fake_sessions(monkeypatch, flown)
    pm.run_matrix(tmp_path, ["case_b"], [1, 2, 3], ["rates"], None, [], 60.0, resume=True)
    assert flown == [cells[1].name]


def test_resume_refuses_a_matrix_flown_otherwise_naming_it(tmp_path, monkeypatch, capsys):
    _fake_sessions(monkeypatch, [])
    pm.run_matrix(tmp_path, ["nominal"], [1], ["rates"], 40.0, [], 60.0)
    parser = argparse.ArgumentParser()
    pm.register(parser.add_subparsers())
    args = parser.parse_args(["px4-matrix", "--out", str(tmp_path), "--resume", "--seeds", "1", "--flights", "rates"])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'matrix.json'}: its cells were flown with --duration 40.0, not None" in err
    (tmp_path / "matrix.json").write_text('{"format": "something else"}')
    args = parser.parse_args(["px4-matrix", "--out", str(tmp_path), "--resume", "--duration", "40"])
    assert args.func(args) == 2
    assert f"{tmp_path / 'matrix.json'}: not a px4-matrix v1 file" in capsys.readouterr().err
    args = parser.parse_args(["px4-matrix", "--resume"])
    assert args.func(args) == 2 and "--resume needs --out" in capsys.readouterr().err
