"""The reproduction report: tables and figures from the committed cell directories alone, and RESULTS.md.

Reads only `<out>/<table>/<task>-<reward>-<algo>/metrics.csv` (the source of truth of every cell) and the
env options its config.json records, so
`python experiments/reproduce.py <table> --report-only` rebuilds everything on a CPU from the committed
results. Numbers to compare against: docs/reference.md §5. The markdown is deterministic (no dates), so the
generated sections of the repository's RESULTS.md can be checked against a fresh rebuild in a test.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np

from cpig_jax.runs import outputs
from envs import returns

# docs/reference.md §5, Table I (sparse rewards, 5 seeds): task -> algo -> final return.
TABLE1 = {
    "navigation": {"cpig": 19.3, "hatd3": 8.9, "hasac": 10.4, "mappo": 4.2},
    "reference": {"cpig": 18.1, "hatd3": 10.4, "hasac": 10.2, "mappo": 3.3},
    "reacher4_2x1": {"cpig": 50.0, "hatd3": 36.8, "hasac": 38.9, "mappo": 24.4},
    "halfcheetah_2x3": {"cpig": 965.0, "hatd3": 805.0, "hasac": 801.2, "mappo": 703.7},
    "hopper_3x1": {"cpig": -4.8, "hatd3": -33.6, "hasac": -16.9, "mappo": -27.9},
    "halfcheetah_6x1": {"cpig": 704.3, "hatd3": 501.6, "hasac": 622.0, "mappo": 533.6},
}
TABLE1_PAPER_ALGOS = ("cpig", "hatd3", "hasac", "mappo")  # the methods whose paper numbers TABLE1 holds
# docs/reference.md §5 has no Table I numbers for MAT, CMAVEN or CMAE: their paper column reads "-".
TABLE1_ALGOS = TABLE1_PAPER_ALGOS + ("mat", "cmaven", "cmae")  # the methods `reproduce.py table1` runs
# The paper's claim (abstract / Table I text): CPIG's average over the six sparse tasks, 291.9, is about
# 20% above the best baseline's (HASAC, 244.3). Checked against TABLE1 in `paper_average_check`.
PAPER_AVERAGE_CLAIM = {"cpig": 291.9, "hasac": 244.3, "gap": 0.20}
# CPIG with the options the exploration diagnosis motivates (docs/design_choices.md): HATD3's n-step TD
# target on Reacher4 (5; on MPE HATD3's is 1, CPIG's default) and a larger Gaussian exploration noise; on
# Navigation also the critic LayerNorm that the critic-value diagnosis motivates (`critic_layer_norm`), which
# Reference gets too.
EXPLORATION_VARIANTS = {
    "reacher4_2x1": (
        "cpig_nstep5",
        "cpig_noise0.3",
        "cpig_nstep5_noise0.3",
        "cpig_wo_cp_nstep5",
        "cpig_wo_ig_nstep5",
        "cpig_critic_ln",
    ),
    "navigation": ("cpig_noise0.3", "cpig_critic_ln"),
    "reference": ("cpig_critic_ln",),
}
# run again in the exploration table's own cells, with the code that logs the stochasticity metrics
EXPLORATION_BASELINES = ("cpig", "hatd3", "hasac")
ABLATION_ALGOS = ("cpig", "cpig_wo_cp", "cpig_wo_ig", "cpig_wo_sr", "cpig_mask_sweep", "cpig_train_select")
# docs/reference.md §5: CPIG covers 83% of the four targets during exploration vs 62% for HASAC.
REACHER_COVERAGE = {"cpig": 0.83, "hasac": 0.62}
# MPE team reward is the MEAN over agents here; the paper's (HARL's) scale sums it over these many agents
# (envs.returns). A cell's config.json may set another n_agents for Navigation; it is read from there.
MPE_AGENTS = {"navigation": 3, "reference": 2}
TITLES = {
    "exploration": "Exploration options for CPIG (sparse rewards): final evaluation return",
    "table1": "Table I (sparse rewards): final evaluation return",
    "ablation": "Ablation (sparse rewards): final evaluation return",
    "reacher": "Reacher4: coverage of the four targets during exploration",
}
NOT_RUN = "not run"


@dataclasses.dataclass(frozen=True)
class Stat:
    """Mean and std over seeds of one metric at a cell's (or sweep point's) last evaluation."""

    mean: float
    std: float
    step: int
    n_seeds: int


def cell_name(task: str, reward: str, algo: str) -> str:
    return f"{task}-{reward}-{algo}"


# The Reacher4 coverage table is read off Table I's Reacher4 cells (the same runs: `train_coverage` of their
# training episodes), so one set of runs serves both tables and none is run twice.
CELL_TABLES = {"reacher": "table1"}


def cell_path(out: Path, table: str, task: str, reward: str, algo: str) -> Path:
    """The directory of a table's cell under the results root `out`."""
    return out / CELL_TABLES.get(table, table) / cell_name(task, reward, algo)


def read_cell(cell_dir: Path, *, every_step: bool = False) -> list[dict] | None:
    """A cell's metrics.csv rows, up to the last step all seeds of each sweep point reached (a cell merged
    from seed parts may hold a part stopped short); `every_step`: all of them."""
    path = cell_dir / "metrics.csv"
    if not path.exists():
        return None
    _, rows = outputs.read_rows(path)
    if not rows:
        return None
    return rows if every_step else outputs.reached_by_every_seed(rows, sweep_keys_of(rows))


def sweep_keys_of(rows: list[dict]) -> tuple[str, ...]:
    """The swept columns of a metrics.csv: those between `seed` and `wall_time`."""
    keys = list(rows[0])
    return tuple(keys[keys.index("seed") + 1 : keys.index("wall_time")])


def methods_of(algo: str, rows: list[dict]) -> dict[str, list[dict]]:
    """Method label -> its rows: the algo itself, or one label per sweep point (`algo[key=value]`)."""
    keys = sweep_keys_of(rows)
    if not keys:
        return {algo: rows}
    return {
        f"{algo}[{outputs.point_label(keys, point)}]": group
        for point, group in outputs.group_by_point(rows, keys).items()
    }


def last_stat(rows: list[dict], column: str) -> Stat | None:
    """Mean/std over seeds of each seed's value of `column` at the last evaluation step.

    train_* columns are NaN in a chunk where no training episode ended; such seeds are left out (nanmean).
    """
    if not rows or column not in rows[0]:
        return None
    last = max(r["step"] for r in rows)
    values = np.array([r[column] for r in rows if r["step"] == last], float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Stat(math.nan, math.nan, int(last), int(values.size))
    return Stat(float(np.mean(finite)), float(np.std(finite)), int(last), int(values.size))


def curve(rows: list[dict], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean over seeds, std over seeds) of `column`, NaNs left out per step."""
    steps = np.array(sorted({r["step"] for r in rows}))
    by_step: dict[int, list[float]] = {}
    for r in rows:
        by_step.setdefault(r["step"], []).append(r[column])
    means, stds = [], []
    for s in steps:
        values = np.array(by_step[s], float)
        values = values[np.isfinite(values)]
        means.append(np.mean(values) if values.size else math.nan)
        stds.append(np.std(values) if values.size else math.nan)
    return steps, np.array(means), np.array(stds)


def ranking(scores: dict[str, float]) -> list[str]:
    """Methods best first; ties keep the given order. Non-finite scores are left out."""
    finite = [m for m in scores if np.isfinite(scores[m])]
    return sorted(finite, key=lambda m: -scores[m])


def tie_groups(order: list[str], scores: dict[str, float]) -> list[list[str]]:
    """`order` (best first, `ranking`'s) cut into runs of methods with the same score: a tie is no order."""
    groups: list[list[str]] = []
    for m in order:
        if groups and scores[m] == scores[groups[-1][0]]:
            groups[-1].append(m)
        else:
            groups.append([m])
    return groups


def ranking_text(order: list[str], scores: dict[str, float]) -> str:
    """A ranking as the tables print it: `a > b = c` (`=` between methods of the same score), `-` if empty."""
    return " > ".join(" = ".join(g) for g in tie_groups(order, scores)) or "-"


def best_agrees(order: list[str], scores: dict[str, float], expected: str, otherwise: str) -> str:
    """Whether `expected` (the paper's best) is our best: `yes`; `tied (a = b)` where it shares our best
    score with other methods (all of them zero, say: no method found the reward); else `otherwise`."""
    top = tie_groups(order, scores)[0]
    if expected in top:
        return "yes" if len(top) == 1 else "tied (" + " = ".join(top) + ")"
    return otherwise


def order_agrees(order: list[str], scores: dict[str, float], theirs: list[str]) -> str:
    """Whether the paper's order `theirs` (of the same methods) is ours: `yes`; `only up to ties` where it is
    one of the orders our ties allow; else `no`."""
    groups = tie_groups(order, scores)
    if all(len(g) == 1 for g in groups):
        return "yes" if order == theirs else "no"
    rank = {m: i for i, g in enumerate(groups) for m in g}
    ranks = [rank[m] for m in theirs]
    return "only up to ties" if ranks == sorted(ranks) else "no"


def relative_gap(value: float, reference: float) -> float:
    """(value - reference) / |reference|: how far CPIG is above the best baseline, as a fraction."""
    if not (np.isfinite(value) and np.isfinite(reference)) or reference == 0:
        return math.nan
    return (value - reference) / abs(reference)


def best_other(scores: dict[str, float], method: str) -> tuple[str, float] | None:
    others = {m: v for m, v in scores.items() if m != method and np.isfinite(v)}
    if not others:
        return None
    name = max(others, key=lambda m: others[m])
    return name, others[name]


def gap_of_averages(
    table: dict[str, dict[str, float]], method: str = "cpig"
) -> tuple[float, str, float, float]:
    """The paper's arithmetic: mean over tasks of `method` vs the baseline with the best mean over tasks.

    Returns (method's average, best baseline, its average, relative gap). Only methods present on every task.
    """
    tasks = list(table)
    algos = [a for a in table[tasks[0]] if all(a in table[t] for t in tasks)]
    averages = {a: float(np.mean([table[t][a] for t in tasks])) for a in algos}
    name, value = best_other(averages, method)
    return averages[method], name, value, relative_gap(averages[method], value)


def mean_of_gaps(table: dict[str, dict[str, float]], method: str = "cpig") -> float:
    """Average over tasks of the per-task gap of `method` over that task's best baseline."""
    gaps = []
    for scores in table.values():
        other = best_other(scores, method)
        if method in scores and other is not None:
            gaps.append(relative_gap(scores[method], other[1]))
    return float(np.mean(gaps)) if gaps else math.nan


def fmt(x: float, digits: int = 2) -> str:
    return "nan" if not np.isfinite(x) else f"{x:.{digits}f}"


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def pct(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:+.1%}"


def stat_text(stat: Stat | None, scale: float = 1.0) -> str:
    if stat is None:
        return NOT_RUN
    return f"{fmt(stat.mean * scale)} +- {fmt(stat.std * scale)}"


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where a report reads cells and writes figures, and how its markdown links to them."""

    out: Path  # results root, e.g. experiments/results/reproduce
    table: str
    reward: str = "sparse"
    label: str = ""  # "CPU-scale" for the CPU fallback protocol: prefixed to every title
    link_root: str = ""  # prefix of figure links (the .md sits in `out`; RESULTS.md at the repo root)
    return_scale: str = "paper"  # envs.returns.RETURN_SCALES: the scale every return of the report is on
    # task -> the sparse reward's env options the set's cells ran when their config.json names none
    reward_options: dict = dataclasses.field(default_factory=dict)

    def cell_dir(self, task: str, algo: str) -> Path:
        return cell_path(self.out, self.table, task, self.reward, algo)

    def figure(self, name: str) -> tuple[Path, str]:
        rel = f"{self.table}/{name}.png"
        return self.out / rel, f"{self.link_root}{rel}"

    def title(self, text: str) -> str:
        return f"{self.label}: {text}" if self.label else text


def cell_env_options(cell_dir: Path) -> dict:
    """The env options a cell's config.json records ({} where it has none, or no config.json)."""
    path = cell_dir / "config.json"
    if not path.exists():
        return {}
    return dict(json.loads(path.read_text()).get("config", {}).get("env_options") or {})


# The exploration table's baselines are Table I methods with Table I's settings, run again in the table's
# own cells for the stochasticity metrics; where such a cell has not run, the same results set's Table I
# cell stands in for its return (labelled STAND_IN_LABEL; its metrics are not shown).
STAND_INS = {"exploration": "table1"}
STAND_IN_LABEL = " (Table I)"


def collect(layout: Layout, cells: list[tuple[str, str]], column: str) -> dict[str, dict[str, tuple]]:
    """task -> method -> (Stat of `column`, rows, the cell's sparse reward text); returns on the layout's
    return scale; methods of a cell that has not run (and has no stand-in, STAND_INS) map to None."""
    found: dict[str, dict[str, tuple]] = {}
    for task, algo in cells:
        cell_dir = layout.cell_dir(task, algo)
        rows = read_cell(cell_dir)
        methods = found.setdefault(task, {})
        label = algo
        if rows is None and layout.table in STAND_INS and algo in EXPLORATION_BASELINES:
            stand_in = cell_path(layout.out, STAND_INS[layout.table], task, layout.reward, algo)
            rows = read_cell(stand_in)
            if rows is not None:
                cell_dir, label = stand_in, algo + STAND_IN_LABEL
        if rows is None:
            methods[algo] = None
            continue
        options = {**layout.reward_options.get(task, {}), **cell_env_options(cell_dir)}
        n_agents = options.get("n_agents", MPE_AGENTS.get(task, 1))
        rows = returns.scale_rows(rows, returns.return_factor(task, n_agents, layout.return_scale))
        reward = reward_text(task, layout.reward, options)
        for method, group in methods_of(label, rows).items():
            methods[method] = (last_stat(group, column), group, reward)
    return found


def reward_text(task: str, reward: str, options: dict) -> str:
    """A cell's sparse MPE reward in a few words, e.g. "all, r=0.3"; "-" for the other tasks."""
    radius = options.get("cover_radius", options.get("goal_radius"))
    if reward != "sparse" or radius is None:
        return "-"
    credit = options.get("sparse_credit", "all")
    return f"{'all' if credit == 'all' else 'per ' + credit}, r={radius:g}"


def report(layout: Layout, cells: list[tuple[str, str]], write_figures: bool = True) -> str:
    """The table's markdown (one section of RESULTS.md); figures written beside the cells."""
    column = "train_coverage" if layout.table == "reacher" else "eval_return"
    found = collect(layout, cells, column)
    header = f"### {layout.title(TITLES[layout.table])}\n\n"
    if all(v is None for methods in found.values() for v in methods.values()):
        return header + f"No cell run yet ({len(cells)} cells: {NOT_RUN}).\n"
    lines = [header.rstrip("\n"), "", note(layout.table), ""]
    lines += result_rows(layout, found)
    lines += ranking_rows(layout, found)
    if layout.table in ("table1", "ablation"):
        lines += gap_rows(layout, found)
    if layout.table == "exploration":
        lines += exploration_rows(layout, cells)
    lines += figure_rows(layout, found, write_figures)
    return "\n".join(lines) + "\n"


EXPLORATION_COLUMNS = ("train_coverage", "action_std_z", "action_std_total")


def exploration_rows(layout: Layout, cells: list[tuple[str, str]]) -> list[str]:
    """What the behaviour policy did: training-episode coverage (Reacher4) and its action stds, each a mean
    +- std over seeds, at the first learning evaluation and the last."""
    lines = ["", "| task | method | " + " | ".join(f"{c}: first -> last" for c in EXPLORATION_COLUMNS) + " |"]
    lines.append("|---|---|" + "---|" * len(EXPLORATION_COLUMNS))
    for task, algo in cells:
        rows = read_cell(layout.cell_dir(task, algo))
        if rows is None:
            continue
        texts = []
        for column in EXPLORATION_COLUMNS:
            if column not in rows[0]:
                texts.append("-")
                continue
            steps, means, stds = curve(rows, column)
            # the std metrics read 0 in warm-up chunks (no learning update)
            live = [
                i for i, m in enumerate(means) if np.isfinite(m) and (m > 0 or column == "train_coverage")
            ]
            if not live:
                texts.append("-")
                continue
            first, last = live[0], live[-1]
            texts.append(f"{fmt(means[first])} -> {fmt(means[last])} +- {fmt(stds[last])}")
        lines.append(f"| {task} | {algo} | " + " | ".join(texts) + " |")
    return lines


def note(table: str) -> str:
    if table == "reacher":
        return (
            "Coverage = fraction of the four targets touched in a training (exploration) episode, column "
            "`train_coverage` of metrics.csv, averaged over the episodes that ended in each evaluation "
            "period; the value shown is mean +- std over seeds at each cell's last evaluation. Paper: "
            "CPIG 83%, HASAC 62% (docs/reference.md §5)."
        )
    return (
        "Final eval return = mean +- std over seeds of each seed's last evaluation (`eval_return` of "
        "metrics.csv, the team reward: the MEAN over agents), shown on the paper's scale, HARL's: the SUM "
        "over agents on MPE (x3 Navigation, x2 Reference; HARL's MPE wrapper gives every agent the sum of "
        "the agents' rewards), the one shared reward on MaMuJoCo (envs/returns.py); the team-mean column "
        "shows MPE's as trained. Rankings and relative gaps do not depend on the scale. Column `reward`: the "
        "cell's sparse MPE reward (`all`: +1 on a step with every target covered, `per landmark` / `per "
        "agent`: +1 per covered target; r = the radius). Absolute returns need not match the paper's (the "
        "sparse thresholds are this project's); the ranking is what is checked."
    ) + (
        f" A baseline marked `{STAND_IN_LABEL.strip()}` has no cell of this table: its return is the same "
        "results set's Table I cell (the same settings), not rerun with the stochasticity metrics."
        if table in STAND_INS
        else ""
    )


def paper_value(table: str, task: str, method: str) -> float | None:
    method = method.removesuffix(STAND_IN_LABEL)
    if table == "reacher":
        return REACHER_COVERAGE.get(method)
    if table == "table1" or method == "cpig":
        return TABLE1.get(task, {}).get(method)
    return None


def result_rows(layout: Layout, found: dict) -> list[str]:
    scaled = any(returns.return_factor(t, 2, layout.return_scale) != 1.0 for t in found)
    scale = layout.return_scale.replace("_", " ")
    head = f"| task | method | reward | steps | seeds | ours ({scale} scale) |"
    head += " ours (team mean) |" if scaled else ""
    lines = [head + " paper |", "|---|---|---|---:|---:|---:|" + ("---:|" if scaled else "") + "---:|"]
    for task, methods in found.items():
        factor = returns.return_factor(task, MPE_AGENTS.get(task, 1), layout.return_scale)
        for method, got in methods.items():
            paper = paper_value(layout.table, task, method)  # None for a sweep point's label
            paper_text = "-" if paper is None else f"{paper:g}"
            stat = None if got is None else got[0]
            steps = "-" if stat is None else f"{stat.step:,}"
            seeds = "-" if stat is None else str(stat.n_seeds)
            reward = "-" if got is None else got[2]
            row = f"| {task} | {method} | {reward} | {steps} | {seeds} | {stat_text(stat)} |"
            if scaled:
                same = factor == 1.0 or layout.table == "reacher"
                row += f" {'-' if same or stat is None else stat_text(stat, 1.0 / factor)} |"
            lines.append(row + f" {paper_text} |")
    return lines


def scores_of(found_task: dict) -> dict[str, float]:
    return {m: got[0].mean for m, got in found_task.items() if got is not None and got[0] is not None}


def ranking_rows(layout: Layout, found: dict) -> list[str]:
    lines = ["", "| task | our ranking | paper's ranking | best method agrees | full order agrees |"]
    lines.append("|---|---|---|---|---|")
    for task, methods in found.items():
        scores = scores_of(methods)
        ours = ranking(scores)
        if layout.table == "exploration":  # no paper numbers for the variants: our ordering only
            lines.append(f"| {task} | {ranking_text(ours, scores)} | - | - | - |")
            continue
        if layout.table == "ablation":
            # the paper gives no ablation numbers (reference §5); its claim: CPIG beats every variant
            best = best_agrees(ours, scores, "cpig", f"no (ours: {ours[0]})") if ours else "-"
            lines.append(f"| {task} | {ranking_text(ours, scores)} | cpig first | {best} | - |")
            continue
        paper_scores = REACHER_COVERAGE if layout.table == "reacher" else TABLE1[task]
        common = [m for m in ours if m in paper_scores]
        theirs = ranking({m: paper_scores[m] for m in common})
        if len(common) < 2:
            lines.append(f"| {task} | {ranking_text(ours, scores)} | - | - | - |")
            continue
        best = best_agrees(common, scores, theirs[0], f"no (paper: {theirs[0]})")
        order = order_agrees(common, scores, theirs)
        missing = len(paper_scores) - len(common)
        if missing:
            order += f" ({len(common)} of {len(paper_scores)} methods run)"
        lines.append(f"| {task} | {ranking_text(common, scores)} | {' > '.join(theirs)} | {best} | {order} |")
    return lines


def gap_rows(layout: Layout, found: dict) -> list[str]:
    """CPIG's relative gap over the best other method, per task, ours and the paper's, and the averages."""
    what = "baseline" if layout.table == "table1" else "ablation variant"
    lines = [
        "",
        f"CPIG over the best {what}, gap = (CPIG - best) / |best|:",
        "",
        "| task | CPIG | best other (ours) | gap (ours) | paper: CPIG | paper: best baseline | gap (paper) |",
        "|---|---:|---|---:|---:|---|---:|",
    ]
    ours_table, paper_table, with_gap = {}, {}, []
    for task, methods in found.items():
        scores = scores_of(methods)
        other = best_other(scores, "cpig")
        paper = TABLE1.get(task, {})
        paper_other = best_other(paper, "cpig")
        p_text = f"{paper['cpig']:g} | {paper_other[0]} {paper_other[1]:g} | "
        p_text += pct(relative_gap(paper["cpig"], paper_other[1]))
        if "cpig" not in scores or other is None:
            lines.append(f"| {task} | - | - | - | {p_text} |")
            continue
        gap = relative_gap(scores["cpig"], other[1])
        lines.append(
            f"| {task} | {fmt(scores['cpig'])} | {other[0]} {fmt(other[1])} | {pct(gap)} | {p_text} |"
        )
        ours_table[task], paper_table[task] = scores, paper
        if np.isfinite(gap):  # a best other of 0 (no method earned anything) gives no gap: left out
            with_gap.append(task)
    if with_gap:
        ours_gaps, paper_gaps = ({t: table[t] for t in with_gap} for table in (ours_table, paper_table))
        lines.append(
            f"| average of the per-task gaps ({plural(len(with_gap), 'task')}) | | | "
            f"{pct(mean_of_gaps(ours_gaps))} "
            f"| | | {pct(mean_of_gaps(paper_gaps))} |"
        )
    if layout.table == "table1":
        # Over the methods with paper numbers (reference §5 has none for MAT): both sides compare one set.
        complete = {
            t: {a: s[a] for a in TABLE1[t]} for t, s in ours_table.items() if all(a in s for a in TABLE1[t])
        }
        if complete:
            c, name, b, gap = gap_of_averages(complete)
            pc, pname, pb, pgap = gap_of_averages({t: TABLE1[t] for t in complete})
            lines.append(
                f"| averages over the {plural(len(complete), 'task')} with all four methods | {fmt(c)} "
                f"| {name} {fmt(b)} | {pct(gap)} | {fmt(pc, 1)} | {pname} {fmt(pb, 1)} | {pct(pgap)} |"
            )
        lines += ["", paper_average_check()]
    return lines


def paper_average_check() -> str:
    """The paper's own Table I arithmetic, recomputed from docs/reference.md §5's numbers."""
    c, name, b, gap = gap_of_averages(TABLE1)
    claim = PAPER_AVERAGE_CLAIM
    return (
        "The paper's claim, recomputed from its Table I (docs/reference.md §5): the averages over the six "
        "sparse tasks are "
        f"CPIG {c:.2f} (paper: {claim['cpig']}) and {name.upper()} {b:.2f} (paper: {claim['hasac']}), a gap "
        f"of {gap:+.1%} (paper: about {claim['gap']:.0%}); the gap of averages is dominated by the two "
        f"HalfCheetah tasks' large returns. The average of the per-task gaps is {mean_of_gaps(TABLE1):+.1%}."
    )


def figure_rows(layout: Layout, found: dict, write: bool) -> list[str]:
    column = "train_coverage" if layout.table == "reacher" else "eval_return"
    lines = [""]
    for task, methods in found.items():
        ran = {m: got[1] for m, got in methods.items() if got is not None}
        if not ran:
            continue
        name = f"{task}-{layout.reward}"
        path, link = layout.figure(name)
        if write:
            plot_methods(ran, "eval_return", path, layout.title(f"{task} ({layout.reward}): eval return"))
        lines.append(f"![{name}]({link})")
        if column == "train_coverage":
            path, link = layout.figure(f"{name}-coverage")
            if write:
                title = layout.title(f"{task} ({layout.reward}): coverage of the training episodes")
                plot_methods(ran, column, path, title, references=REACHER_COVERAGE)
            lines.append(f"![{name}-coverage]({link})")
    return lines


def plot_methods(
    by_method: dict[str, list[dict]], column: str, path: Path, title: str, references: dict | None = None
) -> None:
    """One line per method: mean over seeds of `column`, +- std band; the paper's values dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method, rows in by_method.items():
        steps, means, stds = curve(rows, column)
        n_seeds = len({r["seed"] for r in rows})
        (line,) = ax.plot(steps, means, label=f"{method} ({n_seeds} seeds)")
        ax.fill_between(steps, means - stds, means + stds, color=line.get_color(), alpha=0.2)
        if references and method in references:
            ax.axhline(references[method], color=line.get_color(), ls="--", lw=1, label=f"{method}, paper")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel(column.replace("_", " ") + " (mean +- std over seeds)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def section_name(table: str, scale: str) -> str:
    return table if scale == "paper" else f"{table}-{scale}"


_MARKERS = "<!-- BEGIN GENERATED {name} -->\n", "<!-- END GENERATED {name} -->"


def replace_section(text: str, name: str, body: str) -> str:
    """Replace what lies between the markers of section `name`, keeping everything else as it is."""
    begin, end = (m.format(name=name) for m in _MARKERS)
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if not pattern.search(text):
        raise ValueError(f"no generated section {name!r} (markers {begin.strip()} ... {end}) in the text")
    return pattern.sub(lambda _: begin + body.rstrip("\n") + "\n" + end, text, count=1)


def read_section(text: str, name: str) -> str | None:
    begin, end = (m.format(name=name) for m in _MARKERS)
    match = re.search(re.escape(begin) + r"(.*?)" + re.escape(end), text, re.DOTALL)
    return None if match is None else match.group(1)
