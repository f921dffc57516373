"""`python -m cpig_jax.viz.report RUN_DIR... [--out report.html]`: one self-contained HTML page over run dirs.

Everything comes from each directory's config.json and metrics.csv (the source of truth), so a report can
be made of runs that are still going. A series is one sweep point of one run directory; the page has
- the eval return curves of every series on shared axes (one figure per env and reward type), mean +- std
  over the series' seeds at every evaluation;
- a table of final (last evaluation) and best (best mean over seeds at any evaluation) returns, with the
  number of seeds and their ids;
- the intention metrics over time where the runs log them: codebook perplexity (`perplexity`), fraction of
  codes in use (`code_usage`), and the fraction of a batch in the self-reference set B+
  (`reference_fraction`), mean +- std over seeds, one panel per env as for the returns. A panel, or a
  series in it, without data says why inside the axes (and in a note under the figure): the algorithm
  does not log the metric, or the run has no learning update yet (its warm-up evaluations log zeros);
- the config fields that differ between the run directories, with the sweep grids and seeds;
- each directory's rendered episode (`python -m cpig_jax.viz.render`): a GIF or MP4 embedded, Brax's HTML
  viewer embedded in an iframe (`srcdoc`: it is self-contained) and linked.
Figures are PNGs and videos base64 `data:` URLs inside the page, so the one file is the whole report.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import datetime
import html
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cpig_jax.runs import outputs
from envs import returns

INTENTION_METRICS = {
    "perplexity": "codebook perplexity (codes in effective use)",
    "code_usage": "fraction of codes used in a batch",
    "reference_fraction": "fraction of a batch in the reference set B+",
    "action_std_z": "std of the policy's actions over fresh noise draws z (mask on, no exploration noise)",
    "action_std_total": "std of the exploring actions over everything acting draws (z, mask, Gaussian noise)",
}
EPISODE_GLOBS = ("episode*.gif", "episode*.mp4", "episode*.html")


class ReportError(Exception):
    """A run directory that cannot be read; exit status 2."""


@dataclasses.dataclass(frozen=True)
class RunDir:
    path: Path
    saved: dict[str, Any]  # config.json as written by cpig_jax.run
    rows: list[dict[str, Any]]
    columns: list[str]

    @property
    def config(self) -> dict[str, Any]:
        return self.saved["config"]

    @property
    def sweep_keys(self) -> tuple[str, ...]:
        return tuple(self.saved.get("sweep", {}))

    @property
    def name(self) -> str:
        return self.path.name or str(self.path)


@dataclasses.dataclass(frozen=True)
class Series:
    """One sweep point of one run directory: the rows of all its seeds."""

    run: RunDir
    point: tuple
    rows: list[dict[str, Any]]

    @property
    def label(self) -> str:
        point = outputs.point_label(self.run.sweep_keys, self.point) if self.run.sweep_keys else ""
        return " ".join(filter(None, [f"{self.run.name}:", self.run.config["algo"], point]))

    @property
    def seeds(self) -> list[int]:
        return sorted({r["seed"] for r in self.rows})

    @property
    def seeds_text(self) -> str:
        return seeds_text(len(self.seeds))

    @property
    def warmup_end(self) -> int:
        """Env step of the last warm-up evaluation (its learning metrics are zeros: nothing was learnt)."""
        every = int(self.run.config["eval_every"])
        return math.ceil(int(self.run.config["warmup_steps"]) / every) * every

    def curve(self, column: str, after: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(steps, mean over seeds, std over seeds) of `column` at every evaluation after env step `after`."""
        by_step: dict[int, list[float]] = {}
        for r in (r for r in self.rows if r["step"] > after):
            by_step.setdefault(r["step"], []).append(r[column])
        steps = np.array(sorted(by_step))
        return steps, *(np.array([f(by_step[s]) for s in steps]) for f in (np.mean, np.std))


def read_run(path: Path) -> RunDir:
    try:
        saved = json.loads((path / "config.json").read_text())
        columns, rows = outputs.read_rows(path / "metrics.csv")
    except FileNotFoundError as err:
        raise ReportError(f"{path}: no {Path(err.filename).name} (not a cpig_jax run directory)") from None
    except (OSError, ValueError, KeyError) as err:
        raise ReportError(f"{path}: unreadable run directory ({err})") from None
    if not rows:
        raise ReportError(f"{path}: metrics.csv has no evaluation rows yet")
    return RunDir(path, saved, rows, columns)


def series_of(runs: list[RunDir], return_scale: str = "team_mean") -> list[Series]:
    """Every sweep point of every run, its evaluation returns on `return_scale` (envs.returns)."""
    return [
        Series(run, point, returns.scale_rows(rows, return_factor(run, return_scale)))
        for run in runs
        for point, rows in outputs.group_by_point(run.rows, run.sweep_keys).items()
    ]


def return_factor(run: RunDir, return_scale: str) -> float:
    """What the run's team-mean returns are multiplied by on `return_scale` (the env is built to read its
    agent count, so only when a scale other than the team mean asks for it)."""
    if return_scale == "team_mean":
        return 1.0
    import envs

    config = run.config
    env = envs.make(config["env"], config["reward"], **dict(config.get("env_options") or {}))
    return returns.return_factor(config["env"], env.n_agents, return_scale)


def seeds_text(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def missing_reason(s: Series, column: str) -> str | None:
    """Why series `s` has nothing to plot for `column`, or None when it has data."""
    if column not in s.run.columns:
        return f"not logged by {s.run.config['algo']}"
    after = -1 if column == "eval_return" else s.warmup_end
    if any(r["step"] > after for r in s.rows):
        return None
    last = max(r["step"] for r in s.rows)
    return f"no learning update yet: warm-up until env step {after} (last evaluation at step {last})"


def figure_png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def plot_panels(groups: dict[str, list[Series]], column: str, ylabel: str) -> tuple[str, dict[str, list]]:
    """One panel per group (env), every series' mean +- std of `column` on the panel's shared axes.

    Returns the PNG data URL and, per panel, the (series label, reason) of the series it has no data of
    (`missing_reason`); that reason is written in the axes too: in the middle of an empty panel, else in a
    corner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(groups), figsize=(7.5 * len(groups), 4.5), squeeze=False)
    missing: dict[str, list] = {}
    for ax, (title, members) in zip(axes[0], groups.items(), strict=True):
        drawn = 0
        for i, s in enumerate(members):
            reason = missing_reason(s, column)
            if reason:
                missing.setdefault(title, []).append((s.label, reason))
                continue
            steps, mean, std = s.curve(column, after=-1 if column == "eval_return" else s.warmup_end)
            colour = f"C{i % 10}"
            marker = "o" if len(steps) == 1 else None  # a single evaluation is a point, not a line
            ax.plot(steps, mean, color=colour, lw=2, marker=marker, label=f"{s.label} ({s.seeds_text})")
            ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2)
            drawn += 1
        ax.set_title(title)
        ax.set_xlabel("env steps (per seed)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        notes = missing.get(title, [])
        if drawn:
            ax.legend(fontsize="small")
        if notes and not drawn:
            text = "no data\n" + "\n".join(_wrap(f"{label} - {reason}") for label, reason in notes)
            ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11)
            ax.set_xticks([])
            ax.set_yticks([])
        elif notes:
            text = "\n".join(f"no data for {label} - {reason}" for label, reason in notes)
            ax.text(0.01, 0.01, text, transform=ax.transAxes, ha="left", va="bottom", fontsize=7)
    fig.tight_layout()
    url = figure_png(fig)
    plt.close(fig)
    return url, missing


def _wrap(text: str, width: int = 60) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def env_groups(series: list[Series]) -> dict[str, list[Series]]:
    """The series by env and reward type: one panel each."""
    groups: dict[str, list[Series]] = {}
    for s in series:
        groups.setdefault(f"{s.run.config['env']} ({s.run.config['reward']})", []).append(s)
    return groups


def returns_table(series: list[Series]) -> str:
    head = [
        "series", "env", "seeds", "seed ids", "final step", "final eval return", "best eval return",
        "best at step",
    ]  # fmt: skip
    body = []
    for s in series:
        steps, mean, std = s.curve("eval_return")
        finite = np.where(np.isfinite(mean), mean, -np.inf)
        top = int(np.argmax(finite))
        body.append(
            [
                s.label,
                f"{s.run.config['env']} ({s.run.config['reward']})",
                str(len(s.seeds)),
                ", ".join(map(str, s.seeds)),
                str(int(steps[-1])),
                f"{_num(mean[-1])} &plusmn; {_num(std[-1])}",
                f"{_num(mean[top])} &plusmn; {_num(std[top])}",
                str(int(steps[top])),
            ]
        )
    return _table(head, body, escape_cells=False, table_id="returns")


def missing_notes(column: str, missing: dict[str, list]) -> str:
    """The figure's empty panels and series, in words under it (the same reasons as in the axes)."""
    if not missing:
        return ""
    items = "".join(
        f"<li>{html.escape(panel)}: no data for {html.escape(label)} ({html.escape(reason)})</li>"
        for panel, notes in missing.items()
        for label, reason in notes
    )
    return f'<ul class="notes" id="{column}-notes">{items}</ul>'


def config_differences(runs: list[RunDir]) -> str:
    """The config fields (and sweep grids, seeds) that are not the same in every run directory."""
    if len(runs) == 1:
        run = runs[0]
        sweep = ", ".join(f"{k} = {v}" for k, v in run.saved.get("sweep", {}).items()) or "none"
        seeds = run.saved.get("seeds")
        return f"<p>One run directory: no differences. Seeds {seeds}; sweep: {html.escape(sweep)}.</p>"
    values: dict[str, list[Any]] = {}
    for i, run in enumerate(runs):
        flat = {**run.config, "(sweep)": run.saved.get("sweep", {}), "(seeds)": run.saved.get("seeds")}
        for key, value in flat.items():
            values.setdefault(key, [None] * len(runs))[i] = value
    keys = [k for k, v in values.items() if any(json.dumps(x) != json.dumps(v[0]) for x in v)]
    if not keys:
        return "<p>The run directories have the same config, sweep and seeds.</p>"
    body = [[k, *(json.dumps(v) for v in values[k])] for k in keys]
    return _table(["field", *(r.name for r in runs)], body, table_id="config-differences")


def episode_section(runs: list[RunDir]) -> str:
    parts = []
    for run in runs:
        found = sorted({p for pattern in EPISODE_GLOBS for p in run.path.glob(pattern)})
        for path in found:
            data = base64.b64encode(path.read_bytes()).decode("ascii") if path.suffix != ".html" else ""
            title = html.escape(f"{run.name}/{path.name}")
            if path.suffix == ".gif":
                media = f'<img class="episode" alt="{title}" src="data:image/gif;base64,{data}">'
            elif path.suffix == ".mp4":
                media = f'<video class="episode" controls loop src="data:video/mp4;base64,{data}"></video>'
            else:  # the viewer page is self-contained too: embedded whole, and linked for a full window
                page = html.escape(path.read_text(), quote=True)
                link = f'<a href="{html.escape(path.resolve().as_uri())}">open it in its own window</a>'
                media = f'<iframe class="viewer" srcdoc="{page}"></iframe><br>{link}'
            parts.append(f"<figure><figcaption>{title}</figcaption>{media}</figure>")
    if not parts:
        return "<p>No rendered episode in these run directories (make one with cpig-render RUN_DIR).</p>"
    return "\n".join(parts)


def _num(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else "nan"


def _table(head: list[str], body: list[list[str]], escape_cells: bool = True, table_id: str = "") -> str:
    cell = (lambda c: html.escape(str(c))) if escape_cells else (lambda c: str(c))
    rows = "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in row) + "</tr>" for row in body)
    header = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    return f'<table id="{table_id}"><thead><tr>{header}</tr></thead><tbody>{rows}</tbody></table>'


STYLE = """
body { font-family: sans-serif; margin: 24px; color: #222; }
h1 { font-size: 28px; margin-bottom: 4px; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
td, th { border: 1px solid #bbb; padding: 3px 8px; text-align: left; }
th { background: #eee; }
img.plot { max-width: 100%; }
img.episode, video.episode { max-width: 480px; }
iframe.viewer { width: 720px; height: 500px; border: 1px solid #bbb; }
.meta { color: #666; font-size: 13px; }
ul.notes { color: #555; font-size: 13px; margin-top: 0; }
"""
# Records what the browser decoded and where it put the title and every figure, for tests and a DOM reader.
LOADED_HOOK = """<script>
window.addEventListener("load", () => {
  const decoded = sel => [...document.querySelectorAll(sel)].filter(i => i.complete && i.naturalWidth > 0);
  document.body.dataset.plotsDecoded = decoded("img.plot").length;
  document.body.dataset.episodesDecoded = decoded("img.episode").length;
  for (const el of [document.getElementById("title"), ...document.querySelectorAll("img.plot")]) {
    const r = el.getBoundingClientRect();
    el.dataset.box = [r.left, r.top, r.width, r.height].map(Math.round).join(",");
  }
});
</script>"""


def build_report(
    run_dirs: list[Path], now: datetime.datetime | None = None, return_scale: str = "team_mean"
) -> str:
    """The report page (module docstring) for `run_dirs`, returns on `return_scale` (envs.returns)."""
    runs = [read_run(Path(p)) for p in run_dirs]
    series = series_of(runs, returns.check_scale(return_scale))
    scale_words = {"team_mean": "team mean", "agent_sum": "sum over agents", "paper": "the paper's scale"}
    title = (
        f"cpig_jax report: {len(runs)} run director{'y' if len(runs) == 1 else 'ies'}, {len(series)} series"
    )
    now = now or datetime.datetime.now()
    sections = [
        f'<h1 id="title">{html.escape(title)}</h1>',
        f'<p class="meta">generated {now:%Y-%m-%d %H:%M}; from '
        + ", ".join(html.escape(str(r.path)) for r in runs)
        + "</p>",
        f"<h2>Evaluation return ({scale_words[return_scale]})</h2>",
        f'<img class="plot" id="eval-curves" alt="eval return curves" '
        f'src="{plot_panels(env_groups(series), "eval_return", "eval return")[0]}">',
        f"<h2>Final and best returns, {scale_words[return_scale]} (mean &plusmn; std over seeds)</h2>",
        returns_table(series),
        "<h2>Intention metrics</h2>",
    ]
    logged = False
    for column, meaning in INTENTION_METRICS.items():
        if any(column in run.columns for run in runs):
            logged = True
            url, missing = plot_panels(env_groups(series), column, column)
            sections.append(f"<h3>{html.escape(column)}: {html.escape(meaning)}</h3>")
            sections.append(f'<img class="plot" id="{column}" alt="{column}" src="{url}">')
            sections.append(missing_notes(column, missing))
    if not logged:
        sections.append("<p>None of these runs logs intention metrics (no intention learner).</p>")
    sections += ["<h2>Config differences</h2>", config_differences(runs)]
    sections += ["<h2>Rendered episodes</h2>", episode_section(runs)]
    body = "\n".join(sections)
    return (
        f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{STYLE}</style></head>\n<body>\n{body}\n{LOADED_HOOK}\n</body></html>\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m cpig_jax.viz.report",
        description="One self-contained HTML page over run directories: eval curves (mean +- std over seeds "
        "per sweep point), final and best returns, intention metrics, config differences, rendered episodes.",
    )
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default="report.html", metavar="FILE", help="default report.html")
    parser.add_argument(
        "--return-scale",
        default="team_mean",
        choices=returns.RETURN_SCALES,
        help="team_mean: the team reward as trained (metrics.csv); agent_sum: x n_agents; paper: HARL's, "
        "the sum over agents on MPE, the shared reward on MaMuJoCo (envs/returns.py). Default team_mean",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        page = build_report([Path(p) for p in args.run_dirs], return_scale=args.return_scale)
    except ReportError as err:
        sys.stderr.write(f"cpig_jax.viz.report: error: {' '.join(str(err).split())}\n")
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    outputs.write_text_atomic(out, page)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
