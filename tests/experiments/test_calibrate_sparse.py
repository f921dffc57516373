"""experiments/calibrate_sparse.py: the committed calibration table is what the script prints, the oracles
beat random play by a wide margin on every variant, and the rule picks the envs' defaults."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import envs  # noqa: E402
from experiments import calibrate_sparse as cs  # noqa: E402

MPE = ("navigation", "reference")


@pytest.fixture(scope="module")
def measured():
    """The MPE tasks' rows and tables as the script makes them (full episode counts; every variant scored
    on one rollout: about 10 s each)."""
    tasks = cs.tasks()
    rows = {name: cs.measure(tasks[name]) for name in MPE}
    return rows, {name: "\n".join(cs.table(tasks[name], rows[name])) for name in MPE}


@pytest.mark.slow
def test_the_committed_tables_are_what_the_script_prints(measured):
    _, tables = measured
    committed = cs.OUT.read_text()
    for name in MPE:
        assert tables[name] in committed, name


@pytest.mark.slow
def test_the_oracle_beats_random_play_by_a_wide_margin_on_every_variant(measured):
    rows, _ = measured
    for row in rows["navigation"] + rows["reference"]:
        assert row.oracle_return >= 2 * max(row.random_return, 0.0) + 1.0, row
        assert row.oracle_success_steps >= 5.0, row  # the oracle holds the success for 5+ of 25 steps


@pytest.mark.slow
def test_the_rule_gives_the_envs_defaults(measured):
    """The defaults in envs/mpe are the rule's choice on the measured table (fixed before any learner ran)."""
    rows, _ = measured
    for name in MPE:
        options, _ = cs.choose_default(rows[name], cs.PAPER_BEST[name])
        defaults = envs.env_options(name)
        assert {k: defaults[k] for k in options} == options, name


def rows_for(fractions_and_oracle, credit="all"):
    return [
        cs.Row("navigation", {"sparse_credit": credit, "cover_radius": r}, 3.0, 3.0, oracle, 10.0, 0.0, frac)
        for r, frac, oracle in fractions_and_oracle
    ]


def test_rule_takes_the_smallest_radius_meeting_both_conditions():
    # radius 0.1: random too rare; 0.2: oracle below the paper's best on the sum scale (6 x 3 = 18 < 19.3);
    # 0.3: both met; 0.4 also, but larger
    rows = rows_for([(0.1, 0.001, 10.0), (0.2, 0.02, 6.0), (0.3, 0.02, 7.0), (0.4, 0.5, 9.0)])
    rows += rows_for([(0.1, 0.5, 30.0)], credit="landmark")
    options, why = cs.choose_default(rows, 19.3)
    assert options == {"sparse_credit": "all", "cover_radius": 0.3} and "0.3" in why


def test_rule_falls_back_to_per_target_credit_at_0_1():
    rows = rows_for([(0.1, 0.001, 10.0), (0.2, 0.005, 10.0)]) + rows_for(
        [(0.05, 0.5, 30.0), (0.1, 0.5, 30.0)], credit="landmark"
    )
    options, why = cs.choose_default(rows, 19.3)
    assert options == {"sparse_credit": "landmark", "cover_radius": 0.1} and "per-target" in why
