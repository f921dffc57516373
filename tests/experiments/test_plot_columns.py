"""experiments/plot_columns.py: one line per sweep point of each run directory, reference lines, a PNG."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments import plot_columns  # noqa: E402


def write(path, sweep_values):
    path.mkdir()
    lines = ["step,seed,noise,wall_time,eval_return,train_coverage"]
    for noise in sweep_values:
        for seed in (0, 1):
            for step, cov in ((100, 0.1), (200, 0.2 + seed * 0.1)):
                lines.append(f"{step},{seed},{noise},1.0,0.0,{cov}")
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_sweep_points_are_lines_and_the_figure_is_written(tmp_path):
    write(tmp_path / "a", [0.1, 0.3])
    by_label = plot_columns.series([tmp_path / "a"])
    assert sorted(by_label) == ["a[noise=0.1]", "a[noise=0.3]"]
    steps, means, stds = plot_columns.rr.curve(by_label["a[noise=0.1]"], "train_coverage")
    np.testing.assert_allclose(means, [0.1, 0.25]) and np.testing.assert_allclose(stds, [0.0, 0.05])
    out = tmp_path / "fig.png"
    argv = [str(tmp_path / "a"), "--columns", "train_coverage,eval_return", "--out", str(out)]
    assert plot_columns.main([*argv, "--hline", "train_coverage=0.12:random play"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_directory_without_rows_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no metrics.csv rows"):
        plot_columns.series([tmp_path / "empty"])
