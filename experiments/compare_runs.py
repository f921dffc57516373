"""Whether two runs of one command computed the same numbers: their metrics.csv compared row by row.

    python experiments/compare_runs.py RUN_A RUN_B [--rtol 0]

Each RUN is a run folder (`python -m cpig_jax.run --out RUN`) or a metrics.csv. Rows are matched by
(step, seed) and the sweep columns; `wall_time` is left out. Prints one line per metric column that
differs (its largest absolute difference and the first step where it differs), then a verdict: `identical`
when every value agrees bit for bit (or within `--rtol`, relative), else the first step where any metric
differs. Exit status 0 when identical, 1 when not, 2 when the two runs do not share their rows (other
steps, seeds or columns: not the same command). What it is for: whether a device repeats a run's numbers
(GPU reductions and kernel schedules may reorder float sums), e.g. `device_run.py repeat`.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cpig_jax.runs import outputs  # noqa: E402

IGNORED = ("wall_time",)  # differs between any two runs


class NotComparable(Exception):
    """A run without metrics.csv, or two runs that do not share their columns or rows."""


def metrics_path(run: Path) -> Path:
    path = run / "metrics.csv" if run.is_dir() else run
    if not path.is_file():
        raise NotComparable(f"{run}: no metrics.csv (a run folder or a metrics.csv is expected)")
    return path


def compare(a: Path, b: Path, rtol: float = 0.0) -> dict:
    """{"columns": {name: (max abs difference, first differing step)} of the columns that differ,
    "first_step": the first step any differs (None if none), "rows": matched rows}; NotComparable naming
    what the two runs do not share."""
    (head_a, rows_a), (head_b, rows_b) = (outputs.read_rows(metrics_path(p)) for p in (a, b))
    if head_a != head_b:
        only = sorted(set(head_a) ^ set(head_b))
        named = ", ".join(only) or "the same, in another order"
        raise NotComparable(f"{a} and {b} have other columns ({named})")
    # step, seed and the swept keys (the columns before wall_time: outputs.columns) name a row
    keys = head_a[: head_a.index(outputs.AFTER_SWEEP_COLUMNS[0])]
    values = [c for c in head_a if c not in keys and c not in IGNORED]
    index = lambda rows: {tuple(r[k] for k in keys): r for r in rows}
    by_a, by_b = index(rows_a), index(rows_b)
    if by_a.keys() != by_b.keys():
        missing = sorted(by_a.keys() ^ by_b.keys())[:3]
        raise NotComparable(f"{a} and {b} hold other rows ({keys}: e.g. {missing}): not one command's runs")
    columns: dict[str, tuple[float, int]] = {}
    for key in sorted(by_a):
        ra, rb = by_a[key], by_b[key]
        for c in values:
            x, y = ra[c], rb[c]
            if (math.isnan(x) and math.isnan(y)) or x == y or abs(x - y) <= rtol * max(abs(x), abs(y)):
                continue
            diff = abs(x - y) if math.isfinite(x) and math.isfinite(y) else math.inf
            worst, first = columns.get(c, (0.0, ra["step"]))
            columns[c] = (max(worst, diff), min(first, ra["step"]))
    first_step = min((s for _, s in columns.values()), default=None)
    return {"columns": columns, "first_step": first_step, "rows": len(by_a)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="compare_runs.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    parser.add_argument("--rtol", type=float, default=0.0, help="relative tolerance (default 0: bit for bit)")
    args = parser.parse_args(argv)
    if not (args.rtol >= 0.0 and math.isfinite(args.rtol)):
        parser.error(f"--rtol {args.rtol}: must be a finite number >= 0")
    try:
        result = compare(args.run_a, args.run_b, args.rtol)
    except NotComparable as error:
        print(f"compare_runs.py: {error}", file=sys.stderr)
        return 2
    for c, (diff, step) in sorted(result["columns"].items(), key=lambda kv: kv[1][1]):
        print(f"{c}: largest difference {diff:.3g}, first at step {step}")
    if result["first_step"] is None:
        within = f" within rtol {args.rtol}" if args.rtol else ""
        print(f"identical: {result['rows']} rows, every metric equal{within}")
        return 0
    n = len(result["columns"])
    print(f"differ: first at step {result['first_step']} ({n} metrics differ, {result['rows']} rows)")
    return 1


if __name__ == "__main__":
    sys.exit(main())
