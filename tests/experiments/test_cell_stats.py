"""experiments/cell_stats.py: seed-level statistics of cells, checked on hand-made cells and hand-counted
permutation tests, and against the numbers RESULTS.md quotes from the committed cells."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from experiments import cell_stats

REPO = Path(__file__).resolve().parents[2]
CELLS = REPO / "experiments" / "results" / "reproduce"


def write_cell(path: Path, rows: list[tuple]) -> Path:
    """A cell directory whose metrics.csv holds (step, seed, eval_return, eval_agents_at_goal, q_mean)."""
    path.mkdir(parents=True)
    lines = ["step,seed,wall_time,eval_return,eval_agents_at_goal,q_mean"]
    lines += [f"{step},{seed},0.0,{ret},{goal},{q}" for step, seed, ret, goal, q in rows]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")
    return path


def test_permutation_p_counts_every_split_by_hand():
    # pooled 3, 4, 1, 2 in groups of two: of the 6 splits only {3, 4} reaches the observed 3.5 - 1.5 = 2
    assert cell_stats.permutation_p(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == (1, 6)
    # the reverse: all 6 splits reach the observed -2 ({1, 2} ties it)
    assert cell_stats.permutation_p(np.array([1.0, 2.0]), np.array([3.0, 4.0])) == (6, 6)
    # ties count: every split of equal values reaches the observed 0
    assert cell_stats.permutation_p(np.ones(2), np.ones(3)) == (10, 10)
    # one value against three: {5} alone reaches 5 - 2
    assert cell_stats.permutation_p(np.array([5.0]), np.array([1.0, 2.0, 3.0])) == (1, 4)


def test_the_statistics_of_a_hand_made_cell(tmp_path):
    # seed 0 reaches step 4, seed 1 only step 3: the cut is step 3
    rows = [(1, 0, -1.0, 0.0, 2.0), (2, 0, 1.0, 1.0, -7.0), (3, 0, 3.0, 2.0, 1.0), (4, 0, 9.0, 2.0, 50.0)]
    rows += [(1, 1, 0.0, 0.0, 1.0), (2, 1, 0.0, 0.0, 1.0), (3, 1, 2.0, 1.0, 3.0)]
    cell = write_cell(tmp_path / "nav-sparse-a", rows)
    step = cell_stats.reached(cell_stats.read_cell(cell, every_step=True))
    assert step == 3
    s = cell_stats.cell_stats(cell, step, last=2, early=1)
    assert s.seeds == (0, 1) and s.step == 3
    np.testing.assert_allclose(s.last, [2.0, 1.0])  # (1 + 3) / 2, (0 + 2) / 2
    assert (s.positive, s.evaluations) == (3, 6)  # 1, 3 and 2; step 4 is past the cut
    assert s.goal == ("eval_agents_at_goal", pytest.approx(1.0))  # seeds 1.5 and 0.5
    assert s.early == pytest.approx(-0.5)  # step 1 only: -1 and 0
    np.testing.assert_array_equal(s.q_max, [7.0, 3.0])  # seed 0 |-7| (its 50 at step 4 is past the cut)


def test_the_table_tests_the_first_cell_against_the_others(tmp_path, capsys):
    a = write_cell(tmp_path / "a", [(1, 0, 3.0, 0.0, 0.0), (1, 1, 4.0, 0.0, 0.0)])
    b = write_cell(tmp_path / "b", [(1, 0, 1.0, 0.0, 0.0), (1, 1, 2.0, 0.0, 0.0)])
    assert cell_stats.main([str(a), str(b), "--last", "1"]) == 0
    out = capsys.readouterr().out
    assert "| a | 2 | 3.50 +- 0.50 (3.00, 4.00) | 2 / 2 (100%) |" in out
    assert out.rstrip().endswith("| 1/6 = 0.167 |")
    assert "| 0 (0, 0) | - |" in out  # max |q_mean| of the cell, then per seed


def test_a_directory_without_metrics_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        cell_stats.main([str(tmp_path)])
    assert err.value.code == 2
    assert f"{tmp_path}: no metrics.csv there (not a cell directory)" in capsys.readouterr().err


def test_the_reference_comparison_quoted_in_results_md():
    """RESULTS.md: CPIG with the critic LayerNorm against HATD3 on sparse Reference, 5 seeds each, at the
    last step every seed reached: last-50 means 1.50 and 1.13, p = 54/252."""
    ln = CELLS / "exploration" / "reference-sparse-cpig_critic_ln"
    hatd3 = CELLS / "table1" / "reference-sparse-hatd3"
    step = min(cell_stats.reached(cell_stats.read_cell(c, every_step=True)) for c in (ln, hatd3))
    assert step == 1_674_000
    a, b = (cell_stats.cell_stats(c, step, last=50, early=500_000) for c in (ln, hatd3))
    assert (round(float(np.mean(a.last)), 2), round(float(np.mean(b.last)), 2)) == (1.50, 1.13)
    assert cell_stats.permutation_p(a.last, b.last) == (54, 252)


def test_a_sweep_cell_is_refused_not_mixed_by_seed(tmp_path, capsys):
    # two sweep points of seed 0: pooling them by seed would mix two runs into one seed's numbers
    cell = tmp_path / "sweep"
    cell.mkdir()
    lines = ["step,seed,mask_keep_prob,wall_time,eval_return", "1,0,0.2,0.0,1.0", "1,0,0.8,0.0,2.0"]
    (cell / "metrics.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SystemExit) as err:
        cell_stats.main([str(cell)])
    assert err.value.code == 2
    assert f"{cell}: a sweep cell (mask_keep_prob); name one-point cells only" in capsys.readouterr().err
