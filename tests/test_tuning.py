"""sim-bridge tune (sim_bridge/tuning/): the space file's checks, a run's outputs, stop and
resume of a study, two workers sharing one PostgreSQL study, and the tuner on the batched
simulator (``flights.simulator: batch``: a trial's flights, and several trials, in one batch,
with the take-off phase, scoring what the runner's flights score).

Kept short on purpose (tiny spaces, flights of 2 simulated seconds without the take-off phase, a
few trials): the suite is at its time budget. The PostgreSQL test needs a server:
``bin/test`` starts one and exports TUNE_TEST_POSTGRES_URL; without it the test skips (under CI=true, fails).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml

optuna = pytest.importorskip("optuna")

from companion.config import ConfigError
from companion.control.gains import load_gains
from sim_bridge import tuning
from sim_bridge.cli import main as sim_bridge_main
from sim_bridge.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent

TINY = {
    "name": "tiny",
    "description": "test space",
    "base": "default",
    "parameters": [
        {"gain": "position.k_p", "axes": ["north", "east"], "low": 2.0, "high": 12.0, "scale": "log"},
        {"gain": "attitude.k_p", "axes": ["roll", "pitch"], "low": 3.0, "high": 15.0, "scale": "linear"},
    ],
    "flights": {"scenarios": ["case_c"], "seeds": [1, 2], "duration_s": 2.0, "takeoff": False},
    "objective": {"mse_weights": {"x": 1.0, "y": 1.0, "z": 1.0}, "crash_penalty": 1.0, "trip_penalty": 0.1},
    "study": {"trials": 3, "startup_trials": 2, "prune_startup_trials": 1, "sampler_seed": 3},
    "compare": {"gains": ["default", "paper"], "scenarios": ["case_c"], "seeds": 1, "plot_scenario": "case_c"},
}


def write_space(path: Path, **changes) -> Path:
    d = yaml.safe_load(yaml.safe_dump(TINY))
    for key, value in changes.items():
        node = d
        parts = key.split(".")
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def finished_trials(storage: str, study: str) -> list:
    s = optuna.load_study(study_name=study, storage=storage)
    return [t for t in s.trials if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)]


def finished_in_file(db: Path) -> int:
    """Finished trials in an SQLite study file, read with sqlite3 while another process writes
    it (an Optuna storage opened on a file being created would race its table creation)."""
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)
        try:
            return int(con.execute("SELECT count(*) FROM trials WHERE state IN ('COMPLETE', 'PRUNED')").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:   # no tables yet, or locked for a moment
        return 0


# --- the space file -----------------------------------------------------------------------

@pytest.mark.parametrize("change, key, words", [
    ({"bogus": 1}, "bogus", "unknown key"),
    ({"parameters.0.gain": "position.k_q"}, "parameters[0].gain", "not a tunable gain"),
    ({"parameters.0.gain": "wing.k_p"}, "parameters[0].gain", "SECTION one of position"),
    ({"parameters.0.low": -1.0}, "parameters[0].low", "(0.0, 1000.0]"),
    ({"parameters.0.high": 5000.0}, "parameters[0].high", "(0.0, 1000.0]"),
    ({"parameters.1.low": 20.0}, "parameters[1].high", "must be above low"),
    ({"parameters.0.axes": ["north", "up"]}, "parameters[0].axes[1]", "north, east, down"),
    ({"parameters.0.axes": None}, "parameters[0].axes", "is a vector"),
    ({"parameters.0.scale": "exp"}, "parameters[0].scale", "'log', 'linear'"),
    ({"parameters.1": {"gain": "position.k_p", "axes": ["east"], "low": 1.0, "high": 2.0}}, "parameters[1]",
     "overlaps parameters[0]"),
    ({"flights.seeds": [1, "x"]}, "flights.seeds[1]", "integer"),
    ({"flights.controller": "cascaded_pid"}, "flights.controller", "'ndi_ftsmc'"),
    ({"objective.mse_weights": {"x": 0.0, "y": 0.0, "z": 0.0}}, "objective.mse_weights", "weight > 0"),
    ({"study.trials": 0}, "study.trials", "[1, 100000]"),
])
def test_space_errors_name_file_key_and_allowed_range(tmp_path, change, key, words):
    path = write_space(tmp_path / "bad.yaml", **change)
    with pytest.raises(ConfigError) as ei:
        tuning.load_space(path)
    assert ei.value.source == str(path)
    assert ei.value.key == key
    assert words in str(ei.value)


def test_bad_space_exits_2_before_anything_runs(tmp_path, capsys):
    path = write_space(tmp_path / "bad.yaml", **{"parameters.0.gain": "position.nope"})
    assert sim_bridge_main(["tune", "--space", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "parameters[0].gain" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["case_c", "default"])
def test_the_shipped_space_loads(name):
    space = tuning.load_space(ROOT / "configs" / "tuning" / f"{name}.yaml")
    base = tuning.base_values(space.base, space.params)
    for q in space.params:   # the base gains are inside every range: the first trial flies them
        assert q.low <= base[q.name] <= q.high


def test_the_default_space_flies_all_four_scenarios_on_training_seeds_and_leaves_the_px4_modes_alone():
    """configs/tuning/default.yaml (issue 13, item 4): a default must not be bought on one
    scenario, its training seeds are not the comparison's (2024-2033), and it tunes only what
    the actuator mode alone flies (the PX4-mode sections and the position filter, which every
    output mode uses, keep their values)."""
    space = tuning.load_space(ROOT / "configs" / "tuning" / "default.yaml")
    assert set(space.scenarios) == {"nominal", "case_a", "case_b", "case_c"}
    assert set(space.compare["scenarios"]) == set(space.scenarios)
    for name in space.scenarios:   # the comparison flies the scenario's seed and the ones after it
        first = load_scenario(name).seed
        assert not set(space.seeds) & set(range(first, first + space.compare["seeds"])), name
    assert {q.section for q in space.params} <= {"position", "attitude"}
    assert space.output_mode == "actuators"


def test_the_shipped_tuned_gains_load_and_say_how_they_were_made():
    path = ROOT / "configs" / "gains" / "tuned.yaml"
    g = load_gains("tuned")
    assert g.name == "tuned" and g.observer is not None
    head = path.read_text().split("\nname:")[0]
    assert "sim-bridge tune --space configs/tuning/case_c.yaml" in head
    assert f"position.k_p[north,east] in [2, 14] (log) = {g.position.k_p[0]:.4g}" in head


def test_values_go_to_their_axes_and_round_to_what_the_file_says(tmp_path):
    space = tuning.load_space(write_space(tmp_path / "s.yaml"))
    values = tuning.trial_values(space.params, {"position.k_p[north,east]": 3.14159265,
                                                "attitude.k_p[roll,pitch]": 9.87654321})
    assert values == {"position.k_p[north,east]": 3.142, "attitude.k_p[roll,pitch]": 9.877}
    g = tuning.apply_values(space.base, space.params, values)
    assert g["position"]["k_p"][:2] == [3.142, 3.142]
    assert g["position"]["k_p"][2] == space.base["position"]["k_p"][2]
    assert g["attitude"]["k_p"] == [9.877, 9.877, space.base["attitude"]["k_p"][2]]
    assert space.base["position"]["k_p"][0] != 3.142   # the base is not modified


# --- a run, stop and resume --------------------------------------------------------------

def test_a_run_writes_gains_that_load_and_the_report(tmp_path):
    space = write_space(tmp_path / "tiny.yaml", **{"study.prune_startup_trials": 100})   # 3 complete trials
    out = tmp_path / "out"
    rc = sim_bridge_main(["tune", "--space", str(space), "--out", str(out), "--no-progress"])
    assert rc == 0
    g = load_gains(out / "gains.yaml")
    head = (out / "gains.yaml").read_text().splitlines()[0]
    assert head.startswith("# NDI-FTSMC gains made by sim-bridge tune")
    storage = f"sqlite:///{out / 'study.db'}"
    best = optuna.load_study(study_name="tiny", storage=storage).best_trial
    assert g.position.k_p[0] == g.position.k_p[1] == tuning.round_sig(best.params["position.k_p[north,east]"])
    for name in ("report.md", "convergence.png", "importances.png", "trials.csv", "comparison.json",
                 "winner/winner_case_c_tracking.png"):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    assert "## Comparison" in report and "| case_c | paper |" in report
    assert len(finished_trials(storage, "tiny")) == 3
    first = optuna.load_study(study_name="tiny", storage=storage).trials[0]
    assert first.user_attrs.get("enqueued") == "base gains"   # trial 0 flew the base file


@pytest.mark.parametrize("sig, simulator", [(signal.SIGINT, "runner"), (signal.SIGTERM, "runner"),
                                            (signal.SIGTERM, "batch")], ids=["SIGINT", "SIGTERM", "batch-SIGTERM"])
def test_interrupted_and_resumed_the_study_continues(tmp_path, sig, simulator):
    space = write_space(tmp_path / "tiny.yaml", **{"study.prune_startup_trials": 100, "flights.simulator": simulator,
                                                   "study.batch_trials": 2})
    out = tmp_path / "out"
    storage = f"sqlite:///{out / 'study.db'}"
    cmd = [sys.executable, "-m", "sim_bridge.cli", "tune", "--space", str(space), "--out", str(out),
           "--trials", "50", "--study", "resumed", "--no-progress", "--no-compare"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120.0
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.3)
            n = finished_in_file(out / "study.db")
            if n >= 1:
                break
        assert n >= 1, "no trial finished before the interrupt"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert finished_in_file(out / "study.db") >= 1
    assert "continues the study" in err
    before = optuna.load_study(study_name="resumed", storage=storage)
    done_before = {t.number: t.params for t in finished_trials(storage, "resumed")}
    target = len(done_before) + 2
    rc = sim_bridge_main(["tune", "--space", str(space), "--out", str(out), "--trials", str(target),
                          "--study", "resumed", "--no-progress", "--no-compare"])
    assert rc == 0
    after = optuna.load_study(study_name="resumed", storage=storage)
    assert after._study_id == before._study_id
    assert optuna.get_all_study_names(storage) == ["resumed"]
    done_after = {t.number: t.params for t in finished_trials(storage, "resumed")}
    assert len(done_after) == target
    assert all(done_after[k] == v for k, v in done_before.items())   # the old trials are kept as they were
    assert max(done_after) > max(done_before)
    assert (out / "gains.yaml").is_file()


# --- PostgreSQL: two workers, one study ----------------------------------------------------

POSTGRES_URL = os.environ.get("TUNE_TEST_POSTGRES_URL")


@pytest.mark.skipif(not POSTGRES_URL, reason="no PostgreSQL server: "
                    + os.environ.get("TUNE_TEST_POSTGRES_MISSING", "TUNE_TEST_POSTGRES_URL is not set")
                    + " (bin/test starts one and sets it where it can)")
@pytest.mark.parametrize("simulator", ["runner", "batch"])
def test_two_workers_share_one_postgresql_study(tmp_path, simulator):
    space = write_space(tmp_path / "tiny.yaml", **{"study.prune_startup_trials": 100, "flights.seeds": [1],
                                                   "flights.simulator": simulator, "study.batch_trials": 2})
    study = f"pg-{uuid.uuid4().hex[:8]}"
    rc = sim_bridge_main(["tune", "--space", str(space), "--out", str(tmp_path / "out"), "--storage", POSTGRES_URL,
                          "--study", study, "--trials", "8", "--workers", "2", "--no-progress", "--no-compare"])
    assert rc == 0
    trials = finished_trials(POSTGRES_URL, study)
    assert len(trials) >= 8
    workers = {t.user_attrs.get("worker") for t in trials} - {None}
    assert len(workers) == 2, workers   # both processes flew trials of the one study
    assert load_gains(tmp_path / "out" / "gains.yaml").name == study
    optuna.delete_study(study_name=study, storage=POSTGRES_URL)


def test_a_signal_stops_the_study_at_a_safe_point_and_a_second_one_at_once():
    stop = tuning.StopRequest()
    previous = stop.install()
    try:
        stop.check()                              # nothing asked yet
        signal.raise_signal(signal.SIGTERM)       # only a flag: no exception inside whatever ran
        assert stop.requested
        with pytest.raises(tuning.TuningInterrupted):
            stop.check()
        with pytest.raises(tuning.TuningInterrupted):
            signal.raise_signal(signal.SIGINT)    # the second one stops at once
    finally:
        stop.restore(previous)
    assert signal.getsignal(signal.SIGTERM) is previous[signal.SIGTERM]


# --- the tuner on the batched simulator (issue 13, item 2) ---------------------------------

#: the batch flies the runner's kernels in the runner's order (the states agree to the bit on
#: one machine, tests/test_batched_sim.py); the score parts differ by their summation order
#: (a running sum against np.mean, a few ulp); the bound leaves room for another machine
REL = 1e-12


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=REL, abs_tol=1e-15)


@pytest.mark.parametrize("mode, link_delay_cycles", [("actuators", 0), ("rates", 0), ("attitude", 0), ("rates", 3)])
def test_a_trial_flown_in_one_batch_scores_what_the_runner_flights_score(tmp_path, mode, link_delay_cycles):
    """Three scenarios, two gain sets (the base file and a trial's) in one batch, from the
    ground with the take-off phase, in every output mode (the PX4 modes through the emulated
    PX4's loops, and with a link delay): every flight's take-off ends at the same instant as
    the runner's, and its objective and every part of it are the runner's to rounding."""
    space = tuning.load_space(write_space(tmp_path / "s.yaml", **{"flights.takeoff": True}))
    trial = tmp_path / "trial.yaml"
    g = tuning.apply_values(space.base, space.params, {"position.k_p[north,east]": 7.5,
                                                      "attitude.k_p[roll,pitch]": 11.0})
    if mode != "actuators":   # the PX4 modes fly their own sections (docs/control.md §5)
        g = tuning.apply_values(g, [dataclasses.replace(q, section=q.section + "_px4_modes") for q in space.params],
                                {"position.k_p[north,east]": 3.0, "attitude.k_p[roll,pitch]": 5.0})
    tuning.write_gains(trial, g, "a test trial")
    jobs = [tuning.FlightJob(str(g), name, seed, 2.5, "ndi_ftsmc", mode, True, link_delay_cycles)
            for g in (space.base_path, trial) for name, seed in (("nominal", 0), ("case_c", 11), ("case_a", 12))]
    batch = tuning.fly_batch(jobs, space.objective)
    saw_saturation = False
    for job, b in zip(jobs, batch):
        r = tuning.score_flight(tuning.fly(job), space.objective)
        where = f"{job.scenario} seed {job.seed} {job.gains_path}"
        assert (b["crashed"], b["tripped"]) == (r["crashed"], r["tripped"]) == (False, False), where
        assert _close(b["value"], r["value"]), (where, b["value"], r["value"])
        for axis, v in r["mse"].items():
            assert _close(b["mse"][axis], v), (where, axis, b["mse"][axis], v)
        assert _close(b["effort_n2m2"], r["effort_n2m2"]), where
        assert b["saturation_fraction"] == r["saturation_fraction"], where
        saw_saturation |= r["saturation_fraction"] > 0.0
    assert saw_saturation            # the limit signals are compared where they are set
    assert batch[0]["value"] != batch[3]["value"]   # the two gain sets flew as themselves


def test_a_crash_in_the_batch_is_scored_as_one(tmp_path):
    """Gains too weak to lift the vehicle (thrust limit below hover): the take-off times out,
    the trajectory is flown on the ground, and the batch scores the crash as the runner does;
    the other vehicle of the batch flies on and scores as alone."""
    space = tuning.load_space(write_space(tmp_path / "s.yaml", **{"flights.takeoff": True}))
    weak = tmp_path / "weak.yaml"
    g = tuning.apply_values(space.base, space.params, {"position.k_p[north,east]": 5.0,
                                                       "attitude.k_p[roll,pitch]": 8.0})
    g.setdefault("limits", {})["thrust_max_norm"] = 0.2
    tuning.write_gains(weak, g, "cannot lift off")
    jobs = [tuning.FlightJob(str(p), "case_c", 11, 2.0, "ndi_ftsmc", "actuators", True) for p in (weak, space.base_path)]
    b_weak, b_good = tuning.fly_batch(jobs, space.objective)
    r_weak, r_good = (tuning.score_flight(tuning.fly(j), space.objective) for j in jobs)
    assert b_weak["crashed"] and r_weak["crashed"]
    assert b_weak["crash_reasons"] == r_weak["crash_reasons"] == ["touched the ground during the trajectory"]
    assert _close(b_weak["value"], r_weak["value"]) and b_weak["value"] >= space.objective.crash_penalty
    assert not b_good["crashed"] and _close(b_good["value"], r_good["value"])


def test_a_batch_keeps_its_trials_alive_and_a_dead_batch_is_flown_again(tmp_path):
    """The batch flies outside study.optimize, so it keeps the storage's heartbeat itself
    (tuning.study._Heartbeat): while it beats, another worker's fail_stale_trials leaves its trial
    alone; once it stops (the worker died), the trial is failed and queued again. Real time:
    the storage's heartbeat is a wall-clock lease (beats every 1 s, stale after 3 s here; 20 s
    and 60 s in sim-bridge tune), so a machine stall under 2 s does not matter."""
    import warnings

    from optuna.storages import RDBStorage, RetryFailedTrialCallback, fail_stale_trials
    from optuna.trial import TrialState

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        storage = RDBStorage(f"sqlite:///{tmp_path / 'hb.db'}", heartbeat_interval=1, grace_period=3,
                             failed_trial_callback=RetryFailedTrialCallback(max_retry=1))
        study = optuna.create_study(storage=storage, study_name="hb")
        trial = study.ask()
        trial.suggest_float("x", 0.0, 1.0)
        beat = tuning.study._Heartbeat(study)
        beat.add(trial)
        time.sleep(4.0)                       # four beats, past the grace period
        fail_stale_trials(study)
        assert study.trials[0].state == TrialState.RUNNING
        beat.stop()
        time.sleep(4.0)                       # no beat for longer than the grace period
        fail_stale_trials(study)
    states = [t.state for t in study.trials]
    assert states[0] == TrialState.FAIL and TrialState.WAITING in states[1:]   # queued again


def test_a_trial_value_aggregates_its_flights_as_the_space_says():
    jobs = [tuning.FlightJob("g.yaml", s, k, None, "ndi_ftsmc", "actuators", True)
            for s, k in (("case_c", 1), ("case_c", 2), ("nominal", 0))]
    flights = list(zip(jobs, (2.0, 4.0, 1.0)))
    base = {"case_c/1": 1.0, "case_c/2": 2.0, "nominal/0": 0.5}

    def value(aggregate, b=None):
        return tuning.trial_value(tuning.Objective({"x": 1.0}, 0.0, 0.0, 1.0, 1.0, b is not None, aggregate),
                                  flights, b)

    assert value("flights") == pytest.approx(7.0 / 3.0)
    assert value("scenarios") == pytest.approx(2.0)          # case_c 3, nominal 1
    assert value("worst_scenario") == pytest.approx(3.0)
    assert value("worst_scenario", base) == value("flights", base) == pytest.approx(2.0)   # twice the base everywhere


def test_the_batch_flies_every_output_mode_and_refuses_what_it_does_not_fly(tmp_path):
    for mode in ("rates", "attitude"):
        space = tuning.load_space(write_space(tmp_path / f"{mode}.yaml", **{
            "flights.simulator": "batch", "flights.output_mode": mode, "flights.link_delay_cycles": 2}))
        assert (space.output_mode, space.link_delay_cycles) == (mode, 2)
        assert {(j.output_mode, j.link_delay_cycles) for j in tuning.trial_flights(space, "g.yaml")} == {(mode, 2)}
    path = write_space(tmp_path / "clock.yaml", **{"flights.simulator": "batch", "flights.scenarios": ["hover", "case_c"],
                                                   "flights.duration_s": None})
    with pytest.raises(ConfigError) as ei:
        tuning.load_space(path)
    assert ei.value.key == "flights.simulator" and "duration_s" in str(ei.value)
    path = write_space(tmp_path / "d.yaml", **{"flights.link_delay_cycles": -1})
    with pytest.raises(ConfigError) as ei:
        tuning.load_space(path)
    assert ei.value.key == "flights.link_delay_cycles"
    path = write_space(tmp_path / "s2.yaml", **{"flights.simulator": "bogus"})
    with pytest.raises(ConfigError) as ei:
        tuning.load_space(path)
    assert ei.value.key == "flights.simulator" and "'runner', 'batch'" in str(ei.value)


def test_a_batched_study_runs_writes_its_gains_and_continues(tmp_path):
    """Two batches of two trials (the first with the base gains), then the same command asked
    for two more continues the same study; the comparison flies batched too."""
    space = write_space(tmp_path / "tiny.yaml", **{
        "flights.simulator": "batch", "flights.takeoff": True, "flights.seeds": [1], "study.batch_trials": 2,
        "study.trials": 4, "study.startup_trials": 2, "objective.relative_to_base": True,
        "objective.aggregate": "worst_scenario"})
    out = tmp_path / "out"
    assert sim_bridge_main(["tune", "--space", str(space), "--out", str(out), "--no-progress"]) == 0
    storage = f"sqlite:///{out / 'study.db'}"
    done = finished_trials(storage, "tiny")
    assert len(done) == 4
    assert {t.user_attrs.get("simulator") for t in done} == {"batch"}
    base = optuna.load_study(study_name="tiny", storage=storage).user_attrs["base_flight_values"]
    assert set(base) == {"case_c/1"} and base["case_c/1"] > 0.0   # the base file flown once, kept in the study
    for t in done:   # relative to it
        assert t.value == pytest.approx(t.user_attrs["flight_0"]["value"] / base["case_c/1"], rel=1e-12)
    assert optuna.load_study(study_name="tiny", storage=storage).trials[0].user_attrs.get("enqueued") == "base gains"
    g = load_gains(out / "gains.yaml")
    best = optuna.load_study(study_name="tiny", storage=storage).best_trial
    assert g.position.k_p[0] == tuning.round_sig(best.params["position.k_p[north,east]"])
    cell = yaml.safe_load((out / "comparison.json").read_text())["scenarios"]["case_c"]
    assert set(cell) >= {"winner", "default", "paper"}
    assert (out / "winner" / "winner_case_c_tracking.png").is_file()
    assert sim_bridge_main(["tune", "--space", str(space), "--out", str(out), "--trials", "6",
                            "--no-progress", "--no-compare"]) == 0
    after = finished_trials(storage, "tiny")
    assert len(after) == 6
    assert {t.number: t.params for t in after if t.number in {d.number for d in done}} == \
        {t.number: t.params for t in done}
