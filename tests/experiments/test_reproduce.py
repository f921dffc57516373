"""experiments/reproduce.py and reproduce_report.py: cells, protocols, parallel runs, report, RESULTS.md."""

import dataclasses
import json
import os
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from experiments import reproduce  # noqa: E402
from experiments import reproduce_report as rr  # noqa: E402

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0


def write_metrics(cell_dir, rows, sweep=None):
    """rows: (step, seed, eval_return, train_coverage[, sweep value]) as run.py writes them."""
    cell_dir.mkdir(parents=True)
    cols = ["step", "seed", *([sweep] if sweep else []), "wall_time", "eval_return", "train_coverage"]
    lines = [",".join(cols)]
    for step, seed, ret, cov, *point in rows:
        lines.append(",".join(map(str, [step, seed, *point, 1.0, ret, cov])))
    (cell_dir / "metrics.csv").write_text("\n".join(lines) + "\n")


def two_seeds(cell_dir, final_a, final_b, first=0.0):
    """Two seeds, evaluations at steps 100 and 200; the last one returns final_a and final_b."""
    write_metrics(
        cell_dir, [(100, 0, first, 0), (100, 1, first, 0), (200, 0, final_a, 0), (200, 1, final_b, 0)]
    )


def test_last_evaluation_mean_std_per_cell_and_per_sweep_point(tmp_path):
    rows = [(100, 0, 1, "nan", 0.2), (200, 0, 4, 0.5, 0.2), (200, 1, 6, "nan", 0.2), (200, 0, 9, 1.0, 0.8)]
    write_metrics(tmp_path / "c", rows, sweep="mask_keep_prob")
    methods = rr.methods_of("cpig_mask_sweep", rr.read_cell(tmp_path / "c"))
    assert list(methods) == ["cpig_mask_sweep[mask_keep_prob=0.2]", "cpig_mask_sweep[mask_keep_prob=0.8]"]
    low = methods["cpig_mask_sweep[mask_keep_prob=0.2]"]
    assert rr.last_stat(low, "eval_return") == rr.Stat(5.0, 1.0, 200, 2)
    # train_* is NaN where no training episode ended: that seed is left out of the mean
    assert rr.last_stat(low, "train_coverage") == rr.Stat(0.5, 0.0, 200, 2)
    assert rr.ranking({"a": 1.0, "b": 3.0, "c": float("nan")}) == ["b", "a"]
    assert rr.relative_gap(12.0, 10.0) == pytest.approx(0.2)
    assert rr.relative_gap(-4.8, -16.9) == pytest.approx(12.1 / 16.9)  # negative returns: |best|


def test_rankings_print_ties_and_claim_no_agreement_from_them():
    """Equal scores are a tie, not an order: all-zero cells (no method earned the reward) agree with no
    paper ranking; a paper order that our ties allow agrees only up to them."""
    scores = {"cpig": 0.0, "hatd3": 0.0, "hasac": 0.0}
    order = rr.ranking(scores)
    assert rr.ranking_text(order, scores) == "cpig = hatd3 = hasac"
    assert rr.best_agrees(order, scores, "cpig", "no") == "tied (cpig = hatd3 = hasac)"
    assert rr.order_agrees(order, scores, ["cpig", "hatd3", "hasac"]) == "only up to ties"
    scores = {"a": 3.0, "b": 1.0, "c": 1.0, "d": 0.5}
    order = rr.ranking(scores)
    assert rr.ranking_text(order, scores) == "a > b = c > d"
    assert rr.best_agrees(order, scores, "a", "no") == "yes"
    assert rr.best_agrees(order, scores, "b", "no (paper: b)") == "no (paper: b)"
    assert rr.order_agrees(order, scores, ["a", "c", "b", "d"]) == "only up to ties"
    assert rr.order_agrees(order, scores, ["b", "a", "c", "d"]) == "no"
    distinct = {"a": 2.0, "b": 1.0}
    assert rr.order_agrees(rr.ranking(distinct), distinct, ["a", "b"]) == "yes"
    assert rr.ranking_text([], {}) == "-"


def test_paper_average_claim_arithmetic():
    cpig, name, best, gap = rr.gap_of_averages(rr.TABLE1)
    assert (round(cpig, 2), name, round(best, 2)) == (291.98, "hasac", 244.3)  # the paper writes 291.9
    assert gap == pytest.approx(0.1952, abs=1e-4)  # "about 20%"
    # per task (CPIG - best baseline) / |best|: 8.9/10.4, 7.7/10.4, 11.1/38.9, 160/805, 12.1/16.9, 82.3/622
    assert rr.mean_of_gaps(rr.TABLE1) == pytest.approx(2.92856 / 6, abs=1e-5)
    assert "+19.5% (paper: about 20%)" in rr.paper_average_check()


def test_table1_report_rows_sum_scale_ranking_and_gap(tmp_path):
    cells = reproduce.cells("table1", ["navigation", "hopper_3x1"], None)
    options = {"navigation": {"sparse_credit": "all", "cover_radius": 0.3}}
    layout = rr.Layout(tmp_path, "table1", reward_options=options)
    for algo, (a, b) in {"cpig": (4, 6), "hatd3": (3, 3), "hasac": (1, 1), "mappo": (0, 2)}.items():
        two_seeds(layout.cell_dir("navigation", algo), a, b)
    # a cell whose config.json names its own reward options: they win over the set's
    config = {"config": {"env_options": {"cover_radius": 0.1, "sparse_credit": "landmark"}}}
    (layout.cell_dir("navigation", "mappo") / "config.json").write_text(json.dumps(config))
    for algo, value in {"cpig": -10, "hatd3": -20}.items():
        two_seeds(layout.cell_dir("hopper_3x1", algo), value, value)
    text = rr.report(layout, cells)
    # team mean 5 +- 1, on the paper's scale x 3 agents for Navigation; MuJoCo's shared reward as it is
    assert "| navigation | cpig | all, r=0.3 | 200 | 2 | 15.00 +- 3.00 | 5.00 +- 1.00 | 19.3 |" in text
    mappo = "| navigation | mappo | per landmark, r=0.1 | 200 | 2 | 3.00 +- 3.00 | 1.00 +- 1.00 | 4.2 |"
    assert mappo in text
    assert "| hopper_3x1 | hatd3 | - | 200 | 2 | -20.00 +- 0.00 | - | -33.6 |" in text
    assert "| hopper_3x1 | hasac | - | - | - | not run | - | -16.9 |" in text
    team = rr.report(dataclasses.replace(layout, return_scale="team_mean"), cells, write_figures=False)
    assert "| navigation | cpig | all, r=0.3 | 200 | 2 | 5.00 +- 1.00 | 19.3 |" in team
    assert "ours (team mean scale)" in team and "ours (paper scale)" in text
    # ours cpig > hatd3 > hasac = mappo (both 1.0: a tie, no order); the paper's cpig > hasac > hatd3 > mappo
    assert "| navigation | cpig > hatd3 > hasac = mappo | cpig > hasac > hatd3 > mappo | yes | no |" in text
    assert "| hopper_3x1 | cpig > hatd3 | cpig > hatd3 | yes | yes (2 of 4 methods run) |" in text
    # gaps: (5 - 3) / 3 and (-10 - -20) / 20; the paper's (19.3 - 10.4) / 10.4 and (-4.8 - -16.9) / 16.9
    assert "| navigation | 15.00 | hatd3 9.00 | +66.7% | 19.3 | hasac 10.4 | +85.6% |" in text
    assert "| hopper_3x1 | -10.00 | hatd3 -20.00 | +50.0% | -4.8 | hasac -16.9 | +71.6% |" in text
    assert "| average of the per-task gaps (2 tasks) | | | +58.3% | | | +78.6% |" in text
    # only navigation has all four methods: averages there, ours and the paper's
    assert "| averages over the 1 task with all four methods | 15.00 | hatd3 9.00 | +66.7% | 19.3 |" in text
    assert rr.paper_average_check() in text
    assert "![navigation-sparse](table1/navigation-sparse.png)" in text
    assert (tmp_path / "table1" / "navigation-sparse.png").stat().st_size > 0


def test_reacher_and_ablation_reports(tmp_path):
    layout = rr.Layout(tmp_path, "reacher", label="CPU-scale")
    write_metrics(
        layout.cell_dir("reacher4_2x1", "cpig"), [(100, 0, 0, 0.25), (200, 0, 50, 0.75), (200, 1, 0, 1)]
    )
    text = rr.report(layout, reproduce.cells("reacher", None, None))
    assert text.startswith("### CPU-scale: Reacher4")
    assert "| reacher4_2x1 | cpig | - | 200 | 2 | 0.88 +- 0.12 | 0.83 |" in text
    assert "| reacher4_2x1 | hasac | - | - | - | not run | 0.62 |" in text
    assert "| reacher4_2x1 | hatd3 | - | - | - | not run | - |" in text  # every Table I method
    assert (tmp_path / "reacher" / "reacher4_2x1-sparse-coverage.png").exists()
    layout = rr.Layout(tmp_path, "ablation")
    two_seeds(layout.cell_dir("navigation", "cpig"), 2, 2)
    two_seeds(layout.cell_dir("navigation", "cpig_wo_ig"), 3, 3)
    text = rr.report(layout, reproduce.cells("ablation", ["navigation"], None))
    assert "| navigation | cpig_wo_ig > cpig | cpig first | no (ours: cpig_wo_ig) | - |" in text
    assert "| navigation | 6.00 | cpig_wo_ig 9.00 | -33.3% |" in text  # the paper scale: x 3 agents


def test_exploration_report_stands_in_table1_cells_for_its_missing_baselines(tmp_path):
    """A baseline the exploration table has not rerun shows the same results set's Table I cell, marked;
    one it has rerun shows its own; an option never has a stand-in; the metrics table reads own cells only."""
    layout = rr.Layout(tmp_path, "exploration")
    two_seeds(layout.cell_dir("navigation", "cpig_critic_ln"), 2, 4)
    two_seeds(layout.cell_dir("navigation", "cpig"), -3, -3)  # rerun: its own cell wins over Table I's
    table1 = rr.Layout(tmp_path, "table1")
    for algo, value in {"cpig": 9, "hatd3": 1, "cpig_noise0.3": 7}.items():
        two_seeds(table1.cell_dir("navigation", algo), value, value)
    text = rr.report(layout, reproduce.cells("exploration", ["navigation"], None), write_figures=False)
    assert "| navigation | cpig | - | 200 | 2 | -9.00 +- 0.00 | -3.00 +- 0.00 | 19.3 |" in text
    assert "| navigation | hatd3 (Table I) | - | 200 | 2 | 3.00 +- 0.00 | 1.00 +- 0.00 | - |" in text
    assert "| navigation | hasac | - | - | - | not run | - | - |" in text
    assert "| navigation | cpig_noise0.3 | - | - | - | not run | - | - |" in text
    assert "| navigation | cpig_critic_ln > hatd3 (Table I) > cpig | - |" in text
    assert "`(Table I)` has no cell of this table" in text
    metrics = text.split("action_std_total: first -> last |")[1]
    assert "hatd3" not in metrics and "| navigation | cpig_critic_ln |" in metrics


def test_report_only_on_an_empty_results_dir_says_not_run(tmp_path, capsys):
    assert reproduce.main(["table1", "--report-only", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "No cell run yet (42 cells: not run)." in out  # 6 tasks x 7 methods
    assert (tmp_path / "table1.md").read_text() in out


def test_marker_replacement_keeps_the_hand_written_text():
    text = "# head\nverdict: kept\n<!-- BEGIN GENERATED t -->\nold\n<!-- END GENERATED t -->\ntail kept\n"
    new = rr.replace_section(text, "t", "new table\n")
    kept = "# head\nverdict: kept\n<!-- BEGIN GENERATED t -->\nnew table\n<!-- END GENERATED t -->\n"
    assert new == kept + "tail kept\n"
    assert rr.read_section(new, "t") == "new table\n"
    assert rr.replace_section(new, "t", "new table\n") == new
    with pytest.raises(ValueError, match="no generated section 'u'"):
        rr.replace_section(text, "u", "x")


def test_results_md_matches_the_committed_results():
    """RESULTS.md's generated sections are exactly what --report-only rebuilds from experiments/results."""
    text = (reproduce.REPO / "RESULTS.md").read_text()
    for name, scale, table in reproduce.results_sections():
        expected = reproduce.results_section(table, scale)
        assert rr.read_section(text, name) == expected, name
        if scale.label:
            assert expected.startswith(f"### {scale.label}: ")


def test_every_new_mpe_cell_names_its_sparse_reward_and_old_sets_the_old_one(tmp_path):
    """A sparse MPE cell's command passes its reward options in full: the calibrated env defaults for the
    current sets, radius 0.1 for the sets kept from before the calibration; MuJoCo cells pass none."""
    args = reproduce.build_parser().parse_args(["table1"])
    args.seeds = 3
    for scale, radius in (("cpu", 0.3), ("cpu-r0.1", 0.1), ("paper", 0.3)):
        cell = reproduce.Cell("table1", "reference", "cpig", "sparse", 100, tmp_path / "c")
        argv = reproduce.fresh_argv(cell, reproduce.SCALES[scale], args)
        expected = json.dumps({"goal_radius": radius, "sparse_credit": "all"})
        assert argv[argv.index(f"env_options={expected}") - 1] == "--set", (scale, argv)
    cell = reproduce.Cell("table1", "hopper_3x1", "cpig", "sparse", 100, tmp_path / "c")
    assert not any("env_options" in a for a in reproduce.fresh_argv(cell, reproduce.SCALES["cpu"], args))
    assert [c[0] for c in reproduce.SCALES["cpu-r0.1"].own_cells("table1")] == ["navigation"] * 7 + [
        "reference"
    ] * 7


def test_cpu_scale_gives_every_method_64_wide_networks_and_the_same_update_ratio(tmp_path):
    args = reproduce.build_parser().parse_args(["table1", "--scale", "cpu"])
    args.seeds = 3
    runs = {}
    for algo in ("cpig", "cpig_wo_sr", "hatd3", "hasac", "mappo"):
        cell = reproduce.Cell("table1", "halfcheetah_2x3", algo, "sparse", 100_000, tmp_path / algo)
        argv = reproduce.fresh_argv(cell, reproduce.SCALES["cpu"], args)
        runs[algo] = {argv[i + 1] for i in range(len(argv) - 1) if argv[i] == "--set"}
        assert ["--steps", "100000"] == argv[argv.index("--steps") : argv.index("--steps") + 2]
        assert argv[argv.index("--eval-every") + 1] == "5000"
        # Each method gets its own width keys only (the CLI refuses another algorithm's settings).
        widths = {"hatd3": "harl_hidden=64,64", "hasac": "harl_hidden=64,64", "mappo": "mappo_hidden=64,64"}
        own = widths.get(algo, "actor_hidden=64")
        assert own in runs[algo]
        assert not {"actor_hidden=64", "harl_hidden=64,64", "mappo_hidden=64,64"} - {own} & runs[algo]
    for algo in ("cpig", "cpig_wo_sr", "hatd3", "hasac"):
        assert {"updates_per_step=2", "batch_size=256"} <= runs[algo]
    assert "updates_per_step=2" not in runs["mappo"]  # on-policy: its own rollouts
    cell_dir = reproduce.SCALES["paper"].out / "ablation" / "navigation-sparse-cpig_mask_sweep"
    sweep = reproduce.Cell("ablation", "navigation", "cpig_mask_sweep", "sparse", 10, cell_dir)
    argv = reproduce.fresh_argv(sweep, reproduce.SCALES["paper"], args)
    # the paper protocol adds no settings but the cell's reward options
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert argv[-2:] == ["--sweep", "mask_keep_prob=0.2,0.8"] and [s.split("=")[0] for s in sets] == [
        "env_options"
    ]
    # recorded commands name the cell relative to the repository, so they work in any checkout
    assert (
        argv[argv.index("--out") + 1]
        == "experiments/results/reproduce/ablation/navigation-sparse-cpig_mask_sweep"
    )


def test_budget_refuses_to_start_a_cell_that_cannot_fit(tmp_path, capsys):
    argv = ["table1", "--envs", "navigation", "--algos", "cpig", "--smoke", "--out", str(tmp_path)]
    assert reproduce.main([*argv, "--budget-s", "30", "--cell-s", "60", "--grace-s", "0"]) == 0
    out = capsys.readouterr().out
    assert "[budget] navigation-sparse-cpig: not started: needs ~60 s, 30 s of --budget-s left" in out
    assert not (tmp_path / "table1" / "navigation-sparse-cpig").exists()


class FakeRun:
    def __init__(self, cell_dir):
        self.cell = reproduce.Cell("table1", "navigation", "cpig", "sparse", 100, cell_dir)
        self.signalled, self.signalled_at = 0, 0.0

    def signal(self):
        self.signalled += 1


def test_budget_signals_a_cell_once_it_can_checkpoint_and_again_at_the_deadline(tmp_path):
    started, new = FakeRun(tmp_path / "started"), FakeRun(tmp_path / "new")
    started.cell.dir.mkdir()
    (started.cell.dir / "config.json").write_text("{}")  # written after run.py installs its handler
    reproduce.stop_due([started, new], deadline=100.0, grace_s=10.0, now=80.0)
    assert (started.signalled, new.signalled) == (0, 0)  # not yet in the grace period
    reproduce.stop_due([started, new], deadline=100.0, grace_s=10.0, now=95.0)
    assert (started.signalled, new.signalled) == (1, 0)  # `new` has no handler yet: a signal would kill it
    reproduce.stop_due([started, new], deadline=100.0, grace_s=10.0, now=100.0)
    assert (started.signalled, new.signalled) == (2, 1)  # at the deadline: abort / stop whatever is left


def test_a_finished_cell_run_with_fewer_steps_is_stale_not_rerun(tmp_path, capsys):
    cell_dir = tmp_path / "table1" / "navigation-sparse-cpig"
    two_seeds(cell_dir, 1, 1)
    (cell_dir / "config.json").write_text("{}")
    (cell_dir / "summary.json").write_text(json.dumps({"points": [{"final_step": 200}]}))
    argv = ["table1", "--envs", "navigation", "--algos", "cpig", "--out", str(tmp_path)]
    assert reproduce.main([*argv, "--steps", "200"]) == 0
    assert "[skip] navigation-sparse-cpig: done" in capsys.readouterr().out
    assert reproduce.main([*argv, "--steps", "300"]) == 0
    assert "[stale] navigation-sparse-cpig: stale: finished at step 200 < 300" in capsys.readouterr().out


def test_unknown_env_is_refused_with_the_allowed_names():
    with pytest.raises(SystemExit, match="unknown env.*nope.*navigation, reference"):
        reproduce.cells("table1", ["nope"], None)


def test_a_method_filter_keeps_each_tasks_own_methods_in_the_order_given():
    # the exploration table's variants differ per task: the filter must not give Navigation Reacher4's
    got = reproduce.cells("exploration", ["reacher4_2x1", "navigation"], ["cpig_nstep5", "hatd3", "cpig"])
    assert got == [
        ("reacher4_2x1", "cpig_nstep5"), ("reacher4_2x1", "hatd3"), ("reacher4_2x1", "cpig"),
        ("navigation", "hatd3"), ("navigation", "cpig"),
    ]  # fmt: skip
    with pytest.raises(SystemExit, match="cpig_wo_cp: not a method of the table1 table.*its methods: cmae"):
        reproduce.cells("table1", ["navigation"], ["cpig_wo_cp"])


@pytest.mark.slow
def test_two_cells_side_by_side_stop_on_budget_resume_and_keep_only_small_files(tmp_path, capsys):
    base = ["table1", "--envs", "navigation", "--algos", "cpig,mappo", "--seeds", "2", "--smoke"]
    base += ["--steps", "200", "--out", str(tmp_path), "--parallel", "2"]
    cell_dirs = [tmp_path / "table1" / f"navigation-sparse-{algo}" for algo in ("cpig", "mappo")]
    # The budget's grace period starts at once: each cell gets SIGTERM when its config.json is written,
    # finishes its first chunk (100 steps), checkpoints and exits 143.
    assert reproduce.main([*base, "--budget-s", "400", "--grace-s", "399", "--cell-s", "0.1"]) == 0
    out = capsys.readouterr().out
    for cell_dir in cell_dirs:
        assert f"| {cell_dir.name} | stopped at step 100 (resumable) |" in out
        assert (cell_dir / "checkpoints").is_dir()
    assert reproduce.main(base) == 0  # resumes both, side by side, to 200 steps
    out = capsys.readouterr().out
    assert "[resume] navigation-sparse-cpig" in out and "| navigation | mappo | all, r=0.3 | 200 | 2 |" in out
    for cell_dir in cell_dirs:
        assert f"| {cell_dir.name} | done |" in out
        assert sorted(p.name for p in cell_dir.iterdir()) == sorted(reproduce.SMALL_FILES)
        record = json.loads((cell_dir / "cell.json").read_text())
        assert [s["exit_status"] for s in record["sessions"]] == [143, 0]
        assert [s["reached_step"] for s in record["sessions"]] == [100, 200]
        assert record["device"] == "cpu (cpu)" and record["scale"] == "paper" and record["status"] == "done"
        assert (
            record["command"][:3] == ["python", "-m", "cpig_jax.run"]
            and "--smoke" in record["sessions"][1]["reproduce_command"]
        )
        assert "env steps" in (cell_dir / "log.txt").read_text()
    assert reproduce.main(base) == 0
    assert "[skip] navigation-sparse-cpig: done" in capsys.readouterr().out


@pytest.mark.slow
def test_a_cell_made_in_seed_parts_equals_the_cell_made_at_once(tmp_path, capsys):
    base = ["table1", "--envs", "navigation", "--algos", "hatd3", "--smoke", "--steps", "200"]
    parts, whole = tmp_path / "parts", tmp_path / "whole"
    cell = parts / "table1" / "navigation-sparse-hatd3"
    assert reproduce.main([*base, "--out", str(parts), "--first-seed", "1", "--seeds", "1"]) == 0
    assert (
        "[merge] navigation-sparse-hatd3/seeds_1-1 -> navigation-sparse-hatd3: seeds 1"
        in capsys.readouterr().out
    )
    assert json.loads((cell / "cell.json").read_text())["status"] == "1 of 5 seeds"
    assert reproduce.main([*base, "--out", str(parts), "--first-seed", "0", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "seeds 0, 1" in out and "| navigation | hatd3 | all, r=0.3 | 200 | 2 |" in out
    assert reproduce.main([*base, "--out", str(parts), "--first-seed", "0", "--seeds", "1"]) == 0
    assert (
        "[skip] navigation-sparse-hatd3/seeds_0-0: done (its seeds are in the cell)"
        in capsys.readouterr().out
    )
    assert reproduce.main([*base, "--out", str(parts), "--first-seed", "1", "--seeds", "2"]) == 0
    assert "refused: the cell already holds seed(s) 1; it has 0, 1" in capsys.readouterr().out
    assert not (cell / "seeds_1-2").exists()
    # the same two seeds vmapped together in one run: the same rows, seed by seed
    assert reproduce.main([*base, "--out", str(whole), "--seeds", "2"]) == 0
    merged = rr.read_cell(cell)
    together = rr.read_cell(whole / "table1" / "navigation-sparse-hatd3")
    assert [(r["step"], r["seed"]) for r in merged] == [(r["step"], r["seed"]) for r in together]
    for a, b in zip(merged, together, strict=True):
        assert a["eval_return"] == pytest.approx(b["eval_return"], abs=1e-6)
        assert a["critic_loss"] == pytest.approx(b["critic_loss"], rel=1e-4, abs=1e-6)
    config = json.loads((cell / "config.json").read_text())
    assert config["seeds"] == [0, 1] and config["config"]["n_seeds"] == 2
    assert [p["seeds"] for p in config["parts"]] == [[0], [1]]
    record = json.loads((cell / "cell.json").read_text())
    assert [s["seeds"] for s in record["sessions"]] == [[0], [1]] and record["device"] == "cpu (cpu)"
    assert json.loads((cell / "summary.json").read_text())["points"][0]["seeds"] == [0, 1]
    for part in ("seeds_0-0", "seeds_1-1"):  # each row is stored once: in the cell
        assert sorted(p.name for p in (cell / part).iterdir()) == [
            "cell.json",
            "config.json",
            "log.txt",
            "summary.json",
        ]
    assert "seeds_0-0/log.txt" in (cell / "log.txt").read_text()
    # a cell made in one run is not extended by parts (its log and sessions would be replaced)
    assert reproduce.main([*base, "--out", str(whole), "--first-seed", "2", "--seeds", "1"]) == 0
    assert "was made in one run, not in seed parts" in capsys.readouterr().out


def test_a_seed_part_stopped_short_is_compared_at_the_step_every_seed_reached(tmp_path):
    """Seeds 0-1 stopped at step 200 of 300 (a budget), seed 2 ran to 300: the summary, the report's rows and
    the status stop at 200 with all three seeds; only seed 2 counts as held at 300."""
    whole = tmp_path / "table1" / "navigation-sparse-cpig"
    parts = {
        "seeds_0-1": [(s, seed, s / 100 + seed, 0) for s in (100, 200) for seed in (0, 1)],
        "seeds_2-2": [(s, 2, 10.0 * s / 100, 0) for s in (100, 200, 300)],
    }
    for name, rows in parts.items():
        seeds = sorted({r[1] for r in rows})
        write_metrics(whole / name, rows)
        config = {"config": {"seed": seeds[0], "n_seeds": len(seeds)}, "sweep": {}, "seeds": seeds}
        (whole / name / "config.json").write_text(json.dumps({**config, "runs": [], "command": []}))
        (whole / name / "cell.json").write_text(
            json.dumps({"device": "cpu (cpu)", "platform": "cpu", "device_kind": "cpu", "sessions": []})
        )
        reproduce.merge_part(
            reproduce.Cell(
                "table1", "navigation", "cpig", "sparse", 300, whole / name, whole=whole, first_seed=seeds[0]
            ),
            reproduce.SCALES["paper"],
        )
    (point,) = json.loads((whole / "summary.json").read_text())["points"]
    assert point["seeds"] == [0, 1, 2] and point["final_step"] == 200
    assert point["final_eval_return_mean"] == pytest.approx((2 + 3 + 20) / 3)
    assert max(r["step"] for r in rr.read_cell(whole)) == 200
    assert len(rr.read_cell(whole, every_step=True)) == 7  # the part's last row stays in metrics.csv
    assert rr.last_stat(rr.read_cell(whole), "eval_return").n_seeds == 3
    status = json.loads((whole / "cell.json").read_text())["status"]
    assert status == "3 of 5 seeds; seed(s) 0, 1 stopped at step 200 of 300"
    assert reproduce.merged_seeds(whole, 300) == {2} and reproduce.merged_seeds(whole, 200) == {0, 1, 2}
    # seed 0 alone again: seed 1's rows would stay without the part that made them
    write_metrics(whole / "seeds_0-0", [(s, 0, 1.0, 0) for s in (100, 200, 300)])
    config = {"config": {"seed": 0, "n_seeds": 1}, "sweep": {}, "seeds": [0], "runs": [], "command": []}
    (whole / "seeds_0-0" / "config.json").write_text(json.dumps(config))
    rerun = reproduce.Cell("table1", "navigation", "cpig", "sparse", 300, whole / "seeds_0-0", whole=whole)
    with pytest.raises(SystemExit, match="reruns part of the seeds of the part"):
        reproduce.merge_part(rerun, reproduce.SCALES["paper"])


def one_seed_parts(tmp_path, settings: list[dict]) -> tuple:
    """A cell folder with one one-seed part per entry of `settings` (seed i gets settings[i] in its
    config.json), and `merge(i)`: merge part i into the cell."""
    whole = tmp_path / "table1" / "navigation-sparse-cpig"
    for seed, own in enumerate(settings):
        part = whole / f"seeds_{seed}-{seed}"
        write_metrics(part, [(100, seed, 1.0, 0)])
        config = {"config": {"seed": seed, "n_seeds": 1, **own}, "sweep": {}, "seeds": [seed]}
        (part / "config.json").write_text(json.dumps({**config, "runs": [{"seed": seed}], "command": []}))
        (part / "cell.json").write_text(
            json.dumps({"device": "cpu (cpu)", "platform": "cpu", "device_kind": "cpu", "sessions": []})
        )

    def merge(seed: int) -> None:
        part = whole / f"seeds_{seed}-{seed}"
        cell = reproduce.Cell(
            "table1", "navigation", "cpig", "sparse", 100, part, whole=whole, first_seed=seed
        )
        reproduce.merge_part(cell, reproduce.SCALES["paper"])

    return whole, merge


def test_a_seed_part_with_other_settings_is_not_merged(tmp_path):
    whole, merge = one_seed_parts(tmp_path, [{"actor_lr": 0.1}, {"actor_lr": 0.2}])
    merge(0)
    with pytest.raises(SystemExit, match="differs from the cell in actor_lr"):
        merge(1)
    assert [r["seed"] for r in rr.read_cell(whole)] == [0]


def test_a_seed_part_at_another_update_unroll_merges(tmp_path):
    # the update loop's unroll runs the same updates (a speed setting): a part made at another joins the cell
    whole, merge = one_seed_parts(tmp_path, [{}, {"update_unroll": 10, "updates_per_step": 10}])
    merge(0)
    merge(1)
    assert sorted(r["seed"] for r in rr.read_cell(whole)) == [0, 1]


@pytest.mark.parametrize(
    "extra, merges", [({"matmul_precision": "default"}, True), ({"matmul_precision": "bfloat16"}, False),
                      ({"no_such_key": 1}, False)]
)  # fmt: skip
def test_a_field_an_older_cell_lacks_counts_at_its_default(tmp_path, extra, merges):
    # A cell written before `matmul_precision` existed has no such key; a part made since carries it. At the
    # field's default the part computes what the cell's code did and merges; any other value is refused, and
    # so is a key this version does not know (by name, without a traceback).
    whole, merge = one_seed_parts(tmp_path, [{}, extra])
    merge(0)
    if merges:
        merge(1)
        assert sorted(r["seed"] for r in rr.read_cell(whole)) == [0, 1]
    else:
        key = next(iter(extra))
        match = (
            f"differs from the cell in {key}" if key == "matmul_precision" else f"unknown config key '{key}'"
        )
        with pytest.raises(SystemExit, match=match):
            merge(1)
        assert [r["seed"] for r in rr.read_cell(whole)] == [0]
