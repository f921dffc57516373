"""Seed-level statistics of committed cells, the numbers RESULTS.md's verdict quotes beside the tables.

    python experiments/cell_stats.py CELL [CELL ...] [--last 50] [--at STEP] [--early 500000]

Each CELL is a cell directory (`experiments/results/reproduce/<table>/<task>-<reward>-<algo>`). All cells
are cut at one step, `--at` or else the last step that every seed of every named cell reached (a cell
merged from seed parts may hold seeds that stopped short), so the methods are compared on the same
training length. Per cell, from metrics.csv alone (team-mean returns, as trained):

- `last-K`: each seed's mean `eval_return` over its last K evaluations up to the cut, then mean +- std
  over seeds (the final evaluation is one episode batch per seed; this is the steadier number);
- `positive`: evaluations (seed x step) with a positive return;
- `at goal` / `covered`: the last K evaluations' mean `eval_agents_at_goal` (Reference) or
  `eval_covered_landmarks` (Navigation), where the cell has the column;
- `early`: each seed's mean evaluation over the steps up to `--early`, mean over seeds;
- `max |q_mean|`: the largest |q_mean| logged up to the cut, over the cell and per seed (a critic that
  diverges in one seed and not another shows), where the cell has the column;
- `p`: against the FIRST cell, the exact one-sided permutation test of the difference of the seeds'
  last-K means (first cell's mean minus this cell's): the share of all ways to split the pooled seed
  values into groups of the two sizes whose difference is at least the observed one.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpig_jax.runs import outputs  # noqa: E402
from experiments.reproduce_report import read_cell, sweep_keys_of  # noqa: E402

GOAL_COLUMNS = ("eval_agents_at_goal", "eval_covered_landmarks")


@dataclass(frozen=True)
class CellStats:
    name: str
    seeds: tuple[int, ...]
    step: int  # the cut
    last: np.ndarray  # [seeds] each seed's mean of its last K evaluations
    positive: int
    evaluations: int
    goal: tuple[str, float] | None  # (column, last-K mean over seeds)
    early: float
    q_max: np.ndarray | None  # [seeds] each seed's largest |q_mean| up to the cut


def reached(rows: list[dict]) -> int:
    """The last step every seed of these rows (one sweep point's) reached."""
    return min(outputs.last_step_by_seed(rows).values())


def permutation_p(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """Exact one-sided permutation test of mean(a) - mean(b) > 0: (splits whose difference of means is at
    least the observed one, ties included; all C(n_a + n_b, n_a) splits of the pooled values)."""
    pooled = np.concatenate([a, b])
    n, total = len(a), float(np.sum(pooled))
    observed = float(np.mean(a) - np.mean(b))
    hits = count = 0
    for idx in itertools.combinations(range(len(pooled)), n):
        first = float(np.sum(pooled[list(idx)]))
        diff = first / n - (total - first) / len(b)
        hits += diff >= observed - 1e-12
        count += 1
    return hits, count


def cell_stats(cell: Path, step: int, last: int, early: int, rows: list[dict] | None = None) -> CellStats:
    """`cell`'s statistics at the cut `step`, from its metrics.csv rows (read here unless given)."""
    rows = [r for r in (rows or read_cell(cell, every_step=True)) if int(r["step"]) <= step]
    seeds = tuple(sorted({int(r["seed"]) for r in rows}))
    by_seed = {s: sorted((r for r in rows if int(r["seed"]) == s), key=lambda r: r["step"]) for s in seeds}
    evals = {s: np.array([r["eval_return"] for r in rs], float) for s, rs in by_seed.items()}
    goal = next((c for c in GOAL_COLUMNS if c in rows[0]), None)
    goal_means = [np.mean([r[goal] for r in by_seed[s][-last:]]) for s in seeds] if goal else []
    early_means = [np.mean([r["eval_return"] for r in by_seed[s] if r["step"] <= early]) for s in seeds]
    q = "q_mean" in rows[0]
    return CellStats(
        name=cell.name,
        seeds=seeds,
        step=step,
        last=np.array([np.mean(evals[s][-last:]) for s in seeds]),
        positive=int(sum(np.sum(e > 0) for e in evals.values())),
        evaluations=int(sum(e.size for e in evals.values())),
        goal=None if goal is None else (goal, float(np.mean(goal_means))),
        early=float(np.mean(early_means)),
        q_max=np.array([max(abs(r["q_mean"]) for r in by_seed[s]) for s in seeds]) if q else None,
    )


def table(stats: list[CellStats], last: int, early: int) -> str:
    head = stats[0]
    lines = [
        f"Cut at step {head.step:,}; team-mean returns; `p`: exact one-sided permutation test of "
        f"{head.name}'s last-{last} seed means above each other cell's.",
        "",
        f"| cell | seeds | last-{last} mean +- std (seeds) | positive evaluations | at goal / covered "
        f"(last {last}) | first {early:,} steps | max abs q_mean (seeds) | p |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for s in stats:
        seeds = ", ".join(f"{x:.2f}" for x in s.last)
        goal = "-" if s.goal is None else f"{s.goal[1]:.2f}"
        q = "-" if s.q_max is None else f"{s.q_max.max():.3g} ({', '.join(f'{x:.3g}' for x in s.q_max)})"
        p = "-"
        if s is not head and len(s.last) and len(head.last):
            hits, count = permutation_p(head.last, s.last)
            p = f"{hits}/{count} = {hits / count:.3f}"
        lines.append(
            f"| {s.name} | {len(s.seeds)} | {np.mean(s.last):.2f} +- {np.std(s.last):.2f} ({seeds}) | "
            f"{s.positive:,} / {s.evaluations:,} ({s.positive / s.evaluations:.0%}) | {goal} | "
            f"{s.early:.2f} | {q} | {p} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "cells", nargs="+", type=Path, help="cell directories; the first is tested against the rest"
    )
    p.add_argument("--last", type=int, default=50, help="evaluations per seed in the last-K mean")
    p.add_argument(
        "--at", type=int, default=None, help="cut step (default: the last step every seed reached)"
    )
    p.add_argument("--early", type=int, default=500_000, help="the early mean covers the steps up to this")
    args = p.parse_args(argv)
    if args.last < 1:
        p.error(f"--last={args.last}: must be >= 1")
    rows = {}
    for cell in args.cells:
        if not (cell / "metrics.csv").exists():
            p.error(f"{cell}: no metrics.csv there (not a cell directory)")
        rows[cell] = read_cell(cell, every_step=True)
        if rows[cell] and sweep_keys_of(rows[cell]):
            p.error(
                f"{cell}: a sweep cell ({', '.join(sweep_keys_of(rows[cell]))}); name one-point cells only"
            )
    step = args.at if args.at is not None else min(reached(r) for r in rows.values())
    stats = [cell_stats(c, step, args.last, args.early, rows[c]) for c in args.cells]
    print(table(stats, args.last, args.early))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
