"""`python -m cpig_jax.viz.report` on hand-made run directories (numbers chosen so the table is checked by
hand), and the page in headless Chromium: its screenshot shows the title and both series' curves."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cpig_jax.runs import outputs
from cpig_jax.runs import spec as run_spec
from cpig_jax.viz import report
from tests import browser

# eval_return by (sweep point alpha, seed) at steps 100 (warm-up), 200, 300
CPIG_RETURNS = {
    (0.1, 0): [-20.0, -8.0, -10.0],
    (0.1, 1): [-22.0, -10.0, -14.0],
    (1.0, 0): [-21.0, -15.0, -5.0],
    (1.0, 1): [-19.0, -13.0, -7.0],
}
HATD3_RETURNS = {0: [-30.0, -25.0, -20.0], 1: [-28.0, -27.0, -26.0], 2: [-32.0, -23.0, -23.0]}
STEPS = [100, 200, 300]


def write_run(
    path: Path, algo: str, sweep: list[str], seeds: int, rows: list[dict], first_seed: int = 0
) -> Path:
    sets = ["warmup_steps=100", "eval_every=100", "total_steps=300", "batch_size=64", "n_envs=10"]
    flags = {"env": "navigation", "algo": algo, "seeds": seeds, "seed": first_seed}
    spec = run_spec.resolve(flags, sets, sweep, None)
    path.mkdir()
    outputs.write_json(path / "config.json", run_spec.spec_to_json(spec))
    metrics = sorted({k for r in rows for k in r} - {"step", "seed", "wall_time", *spec.sweep_keys})
    csv = outputs.MetricsCSV(path / "metrics.csv", outputs.columns(spec.sweep_keys, metrics))
    csv.append(rows)
    return path


@pytest.fixture
def run_dirs(tmp_path) -> list[Path]:
    cpig_rows = []
    for (alpha, seed), returns in CPIG_RETURNS.items():
        for i, (step, ret) in enumerate(zip(STEPS, returns, strict=True)):
            learnt = i > 0  # the warm-up evaluation logs zeros for the learning metrics
            cpig_rows.append(
                {
                    "step": step, "seed": seed, "alpha": alpha, "wall_time": 1.0, "eval_return": ret,
                    "eval_return_std": 0.5, "perplexity": 1.0 + i * alpha * learnt,
                    "code_usage": 0.2 * learnt, "reference_fraction": 0.05 * i,
                    "action_std_z": 0.02 * learnt, "action_std_total": 0.1 * learnt,
                }
            )  # fmt: skip
    hatd3_rows = [
        {"step": step, "seed": seed, "wall_time": 1.0, "eval_return": ret, "eval_return_std": 0.5}
        for seed, returns in HATD3_RETURNS.items()
        for step, ret in zip(STEPS, returns, strict=True)
    ]
    a = write_run(tmp_path / "cpig-a", "cpig", ["alpha=0.1,1.0"], 2, cpig_rows)
    b = write_run(tmp_path / "hatd3-b", "hatd3", [], 3, hatd3_rows)
    from PIL import Image

    frames = [Image.new("RGB", (64, 48), colour) for colour in ((200, 30, 30), (30, 200, 30))]
    frames[0].save(a / "episode.gif", save_all=True, append_images=frames[1:], duration=100, loop=0)
    return [a, b]


EARLY_METRICS = ("perplexity", "code_usage", "reference_fraction")  # what the early CPIG run logs


@pytest.fixture
def early_run_dirs(tmp_path) -> list[Path]:
    """A one-seed CPIG run (seed 5) with only its warm-up evaluation, and the HATD3 run of `run_dirs`."""
    rows = [
        {"step": 100, "seed": 5, "wall_time": 1.0, "eval_return": -21.0, "eval_return_std": 0.5,
         "perplexity": 0.0, "code_usage": 0.0, "reference_fraction": 0.0}
    ]  # fmt: skip
    (tmp_path / "early").mkdir()
    early = write_run(tmp_path / "early" / "cpig-early", "cpig", [], 1, rows, first_seed=5)
    hatd3_rows = [
        {"step": step, "seed": seed, "wall_time": 1.0, "eval_return": ret, "eval_return_std": 0.5}
        for seed, returns in HATD3_RETURNS.items()
        for step, ret in zip(STEPS, returns, strict=True)
    ]
    return [early, write_run(tmp_path / "early" / "hatd3-b", "hatd3", [], 3, hatd3_rows)]


def table_rows(page: str, table_id: str) -> list[list[str]]:
    table = re.search(rf'<table id="{table_id}">(.*?)</table>', page, re.S).group(1)
    body = table.split("<tbody>")[1]
    return [re.findall(r"<td>(.*?)</td>", row) for row in body.split("</tr>") if "<td>" in row]


def test_returns_table_is_mean_and_std_over_seeds_per_sweep_point(run_dirs):
    page = report.build_report(run_dirs)
    rows = {r[0]: r for r in table_rows(page, "returns")}
    assert list(rows) == ["cpig-a: cpig alpha=0.1", "cpig-a: cpig alpha=1", "hatd3-b: hatd3"]
    pm = " &plusmn; "
    # alpha=0.1: final (-10, -14) -> -12 +- 2; best mean at step 200: (-8, -10) -> -9 +- 1
    assert rows["cpig-a: cpig alpha=0.1"][2:] == ["2", "0, 1", "300", f"-12{pm}2", f"-9{pm}1", "200"]
    # alpha=1: final (-5, -7) -> -6 +- 1, which is also its best
    assert rows["cpig-a: cpig alpha=1"][4:] == ["300", f"-6{pm}1", f"-6{pm}1", "300"]
    # hatd3: final (-20, -26, -23) -> -23 +- sqrt(6); best at step 300 too (step 200: -25)
    std = f"{np.std([-20.0, -26.0, -23.0]):.4g}"
    assert rows["hatd3-b: hatd3"][2:] == ["3", "0, 1, 2", "300", f"-23{pm}{std}", f"-23{pm}{std}", "300"]


def test_returns_on_the_sum_over_agents_and_the_papers_scale(run_dirs):
    """Navigation has 3 agents: agent_sum and paper (HARL's MPE scale) multiply the team mean by 3."""
    pm = " &plusmn; "
    for scale in ("agent_sum", "paper"):
        page = report.build_report(run_dirs, return_scale=scale)
        rows = {r[0]: r for r in table_rows(page, "returns")}
        assert rows["cpig-a: cpig alpha=0.1"][5:7] == [f"-36{pm}6", f"-27{pm}3"], scale
    assert "Evaluation return (team mean)" in report.build_report(run_dirs)
    assert "Evaluation return (the paper's scale)" in page
    with pytest.raises(ValueError, match="return scale 'total': must be one of team_mean, agent_sum, paper"):
        report.build_report(run_dirs, return_scale="total")


def table_head(page: str, table_id: str) -> list[str]:
    table = re.search(rf'<table id="{table_id}">(.*?)</table>', page, re.S).group(1)
    return re.findall(r"<th>(.*?)</th>", table.split("<tbody>")[0])


def test_seeds_column_counts_and_seed_ids_column_lists(early_run_dirs):
    page = report.build_report(early_run_dirs)
    assert table_head(page, "returns")[:4] == ["series", "env", "seeds", "seed ids"]
    rows = {r[0]: r for r in table_rows(page, "returns")}
    assert rows["cpig-early: cpig"][2:4] == ["1", "5"]  # one seed, whose id is 5
    assert rows["hatd3-b: hatd3"][2:4] == ["3", "0, 1, 2"]
    assert report.seeds_text(1) == "1 seed" and report.seeds_text(3) == "3 seeds"  # the curves' legends


def test_panels_without_data_say_why(early_run_dirs, run_dirs):
    """CPIG before its first learning update and HATD3 (no intention learner) leave the intention panels
    empty: the reasons are written in the axes and listed under each figure."""
    page = report.build_report(early_run_dirs)
    for column in EARLY_METRICS:
        assert f'id="{column}"' in page
        notes = re.search(rf'<ul class="notes" id="{column}-notes">(.*?)</ul>', page, re.S).group(1)
        items = re.findall(r"<li>(.*?)</li>", notes)
        assert len(items) == 2, items
        assert "cpig-early: cpig" in items[0] and "no learning update yet" in items[0]
        assert "warm-up until env step 100" in items[0]
        assert "hatd3-b: hatd3" in items[1] and "not logged by hatd3" in items[1]
    series = {s.label: s for s in report.series_of([report.read_run(p) for p in early_run_dirs])}
    assert report.missing_reason(series["hatd3-b: hatd3"], "eval_return") is None
    assert report.missing_reason(series["hatd3-b: hatd3"], "perplexity") == "not logged by hatd3"
    # Where every series has data there is no note; HATD3's missing metrics are noted in CPIG's panel.
    page = report.build_report(run_dirs)
    notes = re.search(r'<ul class="notes" id="perplexity-notes">(.*?)</ul>', page, re.S).group(1)
    assert re.findall(r"<li>(.*?)</li>", notes) == [
        "navigation (dense): no data for hatd3-b: hatd3 (not logged by hatd3)"
    ]


def test_config_differences_and_sections(run_dirs):
    page = report.build_report(run_dirs)
    differences = {r[0]: r[1:] for r in table_rows(page, "config-differences")}
    assert differences["algo"] == ["&quot;cpig&quot;", "&quot;hatd3&quot;"]
    assert differences["(seeds)"] == ["[0, 1]", "[0, 1, 2]"]
    assert "(sweep)" in differences and "env" not in differences and "eval_every" not in differences
    for column in report.INTENTION_METRICS:  # CPIG logs them; HATD3's directory has none
        assert f'id="{column}"' in page
    assert page.count("data:image/gif;base64,") == 1 and "cpig-a/episode.gif" in page
    assert not re.search(r"(src|href)=\"https?://", page)  # self-contained


def test_one_directory_and_bad_directories(run_dirs, tmp_path, capsys):
    page = report.build_report(run_dirs[1:])
    assert "One run directory: no differences" in page and "No rendered episode" in page
    assert "None of these runs logs intention metrics" in page
    assert report.main([str(tmp_path / "missing"), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err
    assert "config.json" in err and len(err.strip().splitlines()) == 1


def test_report_page_in_headless_chromium_shows_title_and_curves(run_dirs, tmp_path):
    out = tmp_path / "report.html"
    assert report.main([*map(str, run_dirs), "--out", str(out)]) == 0
    size = (1000, 1400)
    dom = browser.run(out, "--dump-dom", f"--window-size={size[0]},{size[1]}", "--hide-scrollbars")
    title = re.search(r"<title>(.*?)</title>", dom).group(1)
    assert title == "cpig_jax report: 2 run directories, 3 series"
    figures = out.read_text().count('<img class="plot"')  # the curves and one per intention metric logged
    assert figures == 1 + len(report.INTENTION_METRICS)  # the CPIG run logs every one
    assert f'data-plots-decoded="{figures}"' in dom and 'data-episodes-decoded="1"' in dom
    boxes = {
        name: [int(v) for v in re.search(rf'id="{name}"[^>]*data-box="([\d,-]+)"', dom).group(1).split(",")]
        for name in ("title", "eval-curves")
    }
    from PIL import Image

    shot = np.asarray(Image.open(browser.screenshot(out, tmp_path / "shot.png", size)).convert("RGB")).astype(
        int
    )
    assert shot.shape[:2] == (size[1], size[0])

    def region(name):
        x, y, w, h = boxes[name]
        return shot[y : y + h, x : x + w]

    dark = np.all(region("title") < 80, axis=-1).mean()
    assert dark > 0.02, f"title box has {dark:.3%} dark (text) pixels"
    curves = region("eval-curves")
    assert curves.shape[0] > 200 and curves.shape[1] > 400
    for colour in ((31, 119, 180), (255, 127, 14), (44, 160, 44)):  # matplotlib C0, C1, C2: the 3 series
        hits = np.all(np.abs(curves - colour) <= 12, axis=-1).sum()
        assert hits > 100, f"curve colour {colour}: {hits} pixels"


def test_report_page_in_headless_chromium_shows_the_seed_columns_and_why_panels_are_empty(
    early_run_dirs, tmp_path
):
    out = tmp_path / "report.html"
    assert report.main([*map(str, early_run_dirs), "--out", str(out)]) == 0
    size = (1000, 1400)
    dom = browser.run(out, "--dump-dom", f"--window-size={size[0]},{size[1]}", "--hide-scrollbars")
    figures = out.read_text().count('<img class="plot"')
    assert figures == 1 + len(EARLY_METRICS)  # the curves and the intention metrics the runs log
    assert f'data-plots-decoded="{figures}"' in dom
    assert "<th>seeds</th><th>seed ids</th>" in dom
    assert dom.count("not logged by hatd3") == 3 and dom.count("no learning update yet") == 3
    box = [int(v) for v in re.search(r'id="perplexity"[^>]*data-box="([\d,-]+)"', dom).group(1).split(",")]
    from PIL import Image

    shot = np.asarray(Image.open(browser.screenshot(out, tmp_path / "shot.png", size)).convert("RGB"))
    x, y, w, h = box
    assert w > 400 and h > 200 and y + h <= size[1], f"perplexity figure at {box} is not in the screenshot"
    # The empty panel's middle holds its "no data" text (dark pixels); an empty axes there is white/grid.
    middle = shot[y + int(0.35 * h) : y + int(0.65 * h), x + int(0.2 * w) : x + int(0.8 * w)].astype(int)
    dark = np.all(middle < 80, axis=-1).mean()
    assert dark > 0.005, f"the empty perplexity panel's middle has {dark:.3%} dark (text) pixels"
