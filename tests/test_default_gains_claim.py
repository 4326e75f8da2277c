"""The headline claim of the shipped default gains, flown: ``configs/gains/default.yaml`` (made by
``sim-bridge tune --space configs/tuning/default.yaml``) beats the hand-tuned gains
(``configs/gains/hand_tuned.yaml``, the old default) on all four scenarios over the 10 unseen
seeds, scored with that space's objective (README "Measured", docs/tuning.md, "The four-scenario
space": nominal -11.6 %, Case A -9.9 %, Case B -12.7 %, Case C -19.3 %).

The comparison is the tuner's own (:func:`sim_bridge.tuning.compare_gains`, on the batched
simulator as the space file says: one batch of 31 flights per gains file, the two batches in two
processes): nominal once (it has no random stream), Cases A-C on the seeds 2024-2033 (the
scenarios' seed and the 9 after it; none of them a training seed of the space).

Where the bounds come from. Every flight is deterministic per (gains file, scenario, seed): the
plant, wind, gusts and noise come from the scenario's seeded streams and nothing depends on the
wall clock. Measured 2026-12-23 (this 2-core machine, load average 3.3-14 from other sessions):
3 runs of this comparison gave the same per-flight objectives, and they agree with the tuner's
run of 2026-12-17 (docs/results/tuning_default/comparison.json, other batch compositions and
an older batch.py) to <= 1.7e-11 relative. So the spread over runs is nil, and what is left
between machines is the last digits of long float computations (the batch and the runner,
two implementations, agree to ~1e-13: tests/test_tuning.py). Hence:

- each figure the docs quote is asserted to its printed precision (half a unit of its last
  digit: 0.05 percentage points for the relative changes, 0.005 of the mantissa for the
  objectives in docs/tuning.md's table), plus REL = 1e-9 relative for the float drift; the
  smallest room measured to a rounding edge is Case B's -12.658 % against -12.7 % quoted
  (0.042 of the 0.05 pp) and Case A's mean 5.5060e-4 against 5.51e-4 (0.0040 of 0.005);
- the claim itself (the default beats the hand-tuned gains) has a margin from the seeds'
  spread: the means' difference is more than the larger of the two seed standard deviations
  (docs/tuning.md's adoption rule; measured 2.1x in Case C, 2.4x in B, 3.4x in A), and the
  default is better on every seed (per-seed change measured -6.5 % (Case A, seed 2028) to
  -23.3 %);
- no flight crashed or tripped a safety path (a crash adds 1.0 to an objective of ~1e-3).

Replacing default.yaml by hand_tuned.yaml makes every relative change 0: 12 of the 14 tests fail
(all but the seeds' and the no-crash checks; measured 2026-12-23 in a worktree, docs/tuning.md).
A small break, default.yaml's roll/pitch k_p 11.81 -> 11.5 (-2.6 %), fails 9 (every quoted figure:
nominal -11.27 %, A -9.66 %, B -12.46 %, C -19.12 %; it still beats the hand-tuned gains).
Cost: 31 flights per gains file in one batch each, the two batches in two processes, 88-127 s
of CPU in all (2026-12-23); 2 min wall at load average 5, 8.5 min at 9-14, so a longer
time-out (a hang guard, not a timing assertion). Not measured on an idle machine (none was).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sim_bridge import tuning
from sim_bridge.scenario import load_scenario
from tolerance import REL_STORED

ROOT = Path(__file__).resolve().parent.parent
SPACE = ROOT / "configs" / "tuning" / "default.yaml"
GAINS = {"default": ROOT / "configs" / "gains" / "default.yaml",
         "hand_tuned": ROOT / "configs" / "gains" / "hand_tuned.yaml"}
SCENARIOS = ("nominal", "case_a", "case_b", "case_c")

# the time-out is a hang guard only (the suite's 300 s would fail it at load 10-14, where the
# comparison took 309-505 s on 2026-12-23)
pytestmark = pytest.mark.timeout(1200)

#: float drift between machines (the flights are deterministic; see the module docstring and
#: tests/tolerance.py)
REL = REL_STORED

#: README / docs/tuning.md: the default against the hand-tuned gains, relative change of the
#: mean objective over the unseen seeds [%], quoted to 0.1
QUOTED_CHANGE_PCT = {"nominal": -11.6, "case_a": -9.9, "case_b": -12.7, "case_c": -19.3}

#: docs/tuning.md's comparison table: mean objective (sd over the seeds), 3 and 2 significant digits
QUOTED_TABLE = {
    "default": {"nominal": (4.17e-4, None), "case_a": (5.51e-4, 4.8e-6), "case_b": (6.28e-4, 1.7e-5),
                "case_c": (8.06e-4, 5.0e-5)},
    "hand_tuned": {"nominal": (4.71e-4, None), "case_a": (6.11e-4, 1.8e-5), "case_b": (7.19e-4, 3.9e-5),
                   "case_c": (9.98e-4, 9.1e-5)},
}


def _half_unit(quoted: float, digits: int) -> float:
    """Half a unit of the last printed digit of ``quoted`` shown with ``digits`` significant digits."""
    return 0.5 * 10.0 ** (math.floor(math.log10(abs(quoted))) - digits + 1)


@pytest.fixture(scope="module")
def comparison():
    space = tuning.load_space(SPACE)
    assert space.simulator == "batch" and tuple(space.compare["scenarios"]) == SCENARIOS
    n_seeds = space.compare["seeds"]
    assert n_seeds == 10
    cmp, _ = tuning.compare_gains(space, {k: str(v) for k, v in GAINS.items()}, SCENARIOS, n_seeds, jobs=2)
    for s in SCENARIOS:
        d, h = (np.array([f["value"] for f in cmp[s][k]["flights"]]) for k in ("default", "hand_tuned"))
        print(f"{s}: default {d.mean():.6e} ± {d.std():.3e}, hand_tuned {h.mean():.6e} ± {h.std():.3e}, "
              f"change {100 * (d.mean() / h.mean() - 1):+.4f} %, per seed "
              f"{100 * (d / h - 1).min():+.3f} to {100 * (d / h - 1).max():+.3f} %")
    return space, cmp


def test_the_comparison_flies_the_unseen_seeds(comparison):
    space, cmp = comparison
    for s in SCENARIOS:
        sc = load_scenario(s)
        want = [sc.seed + k for k in range(10)] if sc.uses_seed else [sc.seed]
        for label in GAINS:
            assert [f["seed"] for f in cmp[s][label]["flights"]] == want
        if sc.uses_seed:
            assert not set(want) & set(space.seeds), "a comparison seed is a training seed"
            assert want == list(range(2024, 2034))


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_default_beats_the_hand_tuned_gains_by_the_quoted_figure(comparison, scenario):
    _, cmp = comparison
    d, h = (cmp[scenario][k]["objective_mean"] for k in ("default", "hand_tuned"))
    change_pct = 100.0 * (d / h - 1.0)
    assert abs(change_pct - QUOTED_CHANGE_PCT[scenario]) <= 0.05 + 100.0 * REL, (
        f"{scenario}: default {d:.6e} against hand_tuned {h:.6e}: {change_pct:+.3f} %, "
        f"docs quote {QUOTED_CHANGE_PCT[scenario]:+.1f} %")


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_documented_table_is_what_flies(comparison, scenario):
    _, cmp = comparison
    for label, rows in QUOTED_TABLE.items():
        mean_q, sd_q = rows[scenario]
        cell = cmp[scenario][label]
        assert abs(cell["objective_mean"] - mean_q) <= _half_unit(mean_q, 3) + REL * mean_q, (label, cell)
        if sd_q is None:
            assert cell["seeds"] == 1 and cell["objective_std"] == 0.0
        else:
            assert abs(cell["objective_std"] - sd_q) <= _half_unit(sd_q, 2) + REL * sd_q, (label, cell)


@pytest.mark.parametrize("scenario", ["case_a", "case_b", "case_c"])
def test_the_default_wins_by_more_than_the_seed_spread_and_on_every_seed(comparison, scenario):
    _, cmp = comparison
    d, h = cmp[scenario]["default"], cmp[scenario]["hand_tuned"]
    margin = h["objective_mean"] - d["objective_mean"]
    spread = max(d["objective_std"], h["objective_std"])
    assert margin > spread, f"{scenario}: default better by {margin:.3e}, the seeds' sd is {spread:.3e}"
    worse = [(a["seed"], a["value"], b["value"]) for a, b in zip(d["flights"], h["flights"])
             if not a["value"] < b["value"]]
    assert not worse, f"{scenario}: the default is not better on seed(s) {worse}"


def test_the_defaults_worst_case_c_seed_beats_the_hand_tuned_mean(comparison):
    # docs/tuning.md: "The winner's worst Case C seed (8.89e-4, seed 2024) is better than the
    # hand-tuned gains' mean."
    _, cmp = comparison
    worst = cmp["case_c"]["default"]["objective_worst"]
    assert worst["seed"] == 2024
    assert abs(worst["value"] - 8.89e-4) <= _half_unit(8.89e-4, 3) + REL * 8.89e-4
    assert worst["value"] < cmp["case_c"]["hand_tuned"]["objective_mean"]


def test_no_flight_crashed_or_tripped(comparison):
    _, cmp = comparison
    for s in SCENARIOS:
        for label in GAINS:
            cell = cmp[s][label]
            assert cell["crashes"] == 0 and cell["trips"] == 0, (s, label, [
                (f["seed"], f["crash_reasons"], f["trip_reasons"]) for f in cell["flights"]
                if f["crashed"] or f["tripped"]])
