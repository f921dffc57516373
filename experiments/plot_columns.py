"""Curves of metrics.csv columns from run directories, one panel per column, to a PNG.

    python experiments/plot_columns.py RUN_DIR [RUN_DIR ...] --columns train_coverage,action_std_z \
        --out figure.png [--title TEXT] [--hline train_coverage=0.12]

Every sweep point of every run directory is one line (mean over its seeds, +- std band), labelled
`<dir>[key=value]`; `--hline COLUMN=VALUE` draws a dashed reference line on that column's panel (e.g. what
random play reaches). For figures of diagnostic runs that are not table cells (RESULTS.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python experiments/plot_columns.py`: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import reproduce_report as rr  # noqa: E402


def series(run_dirs: list[Path]) -> dict[str, list[dict]]:
    """label -> rows, for every sweep point of every run directory."""
    out: dict[str, list[dict]] = {}
    for run in run_dirs:
        rows = rr.read_cell(run)
        if rows is None:
            raise SystemExit(f"{run}: no metrics.csv rows")
        out.update(rr.methods_of(run.name, rows))
    return out


def plot(by_label: dict[str, list[dict]], columns: list[str], path: Path, title: str, hlines: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(columns), figsize=(5.5 * len(columns), 4.2), squeeze=False)
    for ax, column in zip(axes[0], columns, strict=True):
        for label, rows in by_label.items():
            if column not in rows[0]:
                continue
            steps, means, stds = rr.curve(rows, column)
            (line,) = ax.plot(steps, means, label=label)
            ax.fill_between(steps, means - stds, means + stds, color=line.get_color(), alpha=0.2)
        if column in hlines:
            ax.axhline(hlines[column][0], color="k", ls="--", lw=1, label=hlines[column][1])
        ax.set_xlabel("env steps (per seed)")
        ax.set_ylabel(column.replace("_", " ") + " (mean +- std over seeds)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--columns", required=True, help="comma-separated metrics.csv columns")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default="")
    p.add_argument("--hline", action="append", default=[], metavar="COLUMN=VALUE[:LABEL]")
    args = p.parse_args(argv)
    hlines = {}
    for item in args.hline:
        column, _, rest = item.partition("=")
        value, _, label = rest.partition(":")
        hlines[column] = (float(value), label or f"{column} = {value}")
    plot(series(args.run_dirs), args.columns.split(","), args.out, args.title, hlines)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
