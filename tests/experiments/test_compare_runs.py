"""compare_runs.py: two runs' metrics.csv compared row by row, worked out by hand."""

from pathlib import Path

from experiments import compare_runs

HEADER = "step,seed,wall_time,eval_return,eval_return_std,critic_loss\n"


def run(tmp_path: Path, name: str, rows: list[str]) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    (folder / "metrics.csv").write_text(HEADER + "".join(r + "\n" for r in rows))
    return folder


ROWS = [
    "100,0,1.5,-1.25,0.5,0.125",
    "100,1,1.5,-2.0,0.25,0.5",
    "200,0,3.0,-1.0,0.5,nan",
    "200,1,3.1,-1.5,0.5,0.25",
]


def test_the_same_numbers_are_identical_whatever_the_wall_time(tmp_path, capsys):
    a = run(tmp_path, "a", ROWS)
    b = run(tmp_path, "b", [r.replace(",1.5,", ",9.0,", 1) for r in ROWS])  # other wall times only
    assert compare_runs.main([str(a), str(b / "metrics.csv")]) == 0
    assert capsys.readouterr().out.strip() == "identical: 4 rows, every metric equal"


def test_a_difference_names_its_column_its_size_and_the_first_step(tmp_path, capsys):
    a = run(tmp_path, "a", ROWS)
    changed = [*ROWS]
    changed[3] = "200,1,3.1,-1.5,0.5,0.2505"  # critic_loss of seed 1 at step 200: 0.0005 off
    changed[1] = "100,1,1.5,-2.0,0.25,0.5"  # as before
    b = run(tmp_path, "b", changed)
    assert compare_runs.main([str(a), str(b)]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines == ["critic_loss: largest difference 0.0005, first at step 200",
                     "differ: first at step 200 (1 metrics differ, 4 rows)"]  # fmt: skip
    assert compare_runs.main([str(a), str(b), "--rtol", "0.01"]) == 0  # 0.0005 / 0.2505 < 1%
    assert compare_runs.main([str(a), str(b), "--rtol", "0.001"]) == 1


def test_runs_of_other_steps_or_columns_are_not_compared(tmp_path, capsys):
    a = run(tmp_path, "a", ROWS)
    shorter = run(tmp_path, "b", ROWS[:2])
    assert compare_runs.main([str(a), str(shorter)]) == 2
    assert "hold other rows" in capsys.readouterr().err
    other = tmp_path / "c.csv"
    other.write_text(HEADER.replace("critic_loss", "actor_loss") + ROWS[0] + "\n")
    assert compare_runs.main([str(a), str(other)]) == 2
    assert "other columns (actor_loss, critic_loss)" in capsys.readouterr().err
    assert compare_runs.main([str(a), str(tmp_path / "missing")]) == 2
    assert "no metrics.csv" in capsys.readouterr().err
