"""experiments/reproduce.py: one command per paper table, resumable, checked against SPEC section 5."""

import os
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from experiments import reproduce  # noqa: E402


def write_metrics(cell_dir, rows):
    cell_dir.mkdir(parents=True)
    lines = ["step,seed,eval_return,train_coverage"]
    lines += [f"{step},{seed},{ret},{cov}" for step, seed, ret, cov in rows]
    (cell_dir / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_ordering_against_the_paper():
    paper = reproduce.TABLE1["navigation"]  # cpig 19.3 > hasac 10.4 > hatd3 8.9 > mappo 4.2
    assert (
        reproduce.ordering({"cpig": 3.0, "hatd3": 1.0}, paper) == "best agrees; ranking cpig > hatd3 (same)"
    )
    text = reproduce.ordering({"cpig": 1.0, "hatd3": 2.0, "hasac": 0.5}, paper)
    assert text.startswith("best differs (ours hatd3, paper cpig)")
    assert text.endswith("(paper: cpig > hasac > hatd3)")
    assert reproduce.ordering({"cpig": 1.0}, paper) == "-"


def test_report_takes_the_last_evaluation_of_every_seed(tmp_path):
    # cpig: last eval (step 200) returns 4 and 6 -> 5.00 +- 1.00; hatd3 only has step 100
    write_metrics(
        tmp_path / "table1" / "navigation-cpig",
        [(100, 0, 1, 0), (100, 1, 1, 0), (200, 0, 4, 0), (200, 1, 6, 0)],
    )
    write_metrics(tmp_path / "table1" / "navigation-hatd3", [(100, 0, 2, 0), (100, 1, 3, 0)])
    cells = reproduce.cells("table1", ["navigation"], ["cpig", "hatd3", "mappo"])
    text = reproduce.report("table1", tmp_path, cells)
    assert "| navigation | cpig | 200 | 5.00 +- 1.00 | 19.3 |" in text
    assert "| navigation | hatd3 | 100 | 2.50 +- 0.50 | 8.9 |" in text
    assert "| navigation | mappo | - | not run | 4.2 |" in text
    assert "| navigation | best agrees; ranking cpig > hatd3 (same) |" in text


def test_unknown_env_is_refused_with_the_allowed_names():
    with pytest.raises(SystemExit, match="unknown env.*nope.*navigation, reference"):
        reproduce.cells("table1", ["nope"], None)


@pytest.mark.slow
def test_table1_cell_runs_resumes_and_is_skipped_when_done(tmp_path, capsys):
    base = [
        "table1",
        "--envs",
        "navigation",
        "--algos",
        "cpig",
        "--seeds",
        "2",
        "--smoke",
        "--out",
        str(tmp_path),
    ]
    assert reproduce.main([*base, "--steps", "200"]) == 0
    assert "| navigation | cpig | 200 |" in capsys.readouterr().out
    assert reproduce.main([*base, "--steps", "300"]) == 0  # resumes from the step-200 checkpoint
    out = capsys.readouterr().out
    assert "[resume] navigation-cpig to 300 steps" in out and "| navigation | cpig | 300 |" in out
    assert reproduce.main([*base, "--steps", "300"]) == 0
    out = capsys.readouterr().out
    assert "[skip] navigation-cpig: done" in out
    assert (tmp_path / "table1.md").read_text().count("| navigation | cpig | 300 |") == 1
