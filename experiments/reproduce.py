"""Reproduce the paper's comparisons with one command each, resumably, and check them against SPEC section 5.

    python experiments/reproduce.py table1     # sparse rewards, CPIG vs HATD3 / HASAC / MAPPO, 5 seeds
    python experiments/reproduce.py ablation   # CPIG vs CPIG-w/o-CP / -w/o-IG / -w/o-SR (sparse)
    python experiments/reproduce.py reacher    # Reacher4 target coverage during exploration, CPIG vs HASAC
    python experiments/reproduce.py table2     # timings: runs experiments/bench_time.py section 1

Each (env, algo) cell is one `python -m cpig_jax.run` (all seeds vmapped in one program) writing to
`--out/<table>/<env>-<algo>/`. Running the same command again skips finished cells and resumes unfinished
ones from their last checkpoint, so a reproduction can be spread over several sessions or machines. When all
cells are done (or with --report-only, whatever is done), one markdown table is printed and written to
`--out/<table>.md`: the final evaluation return (mean +- std over seeds) of each cell next to the paper's
number, and per env whether the ordering of the methods agrees with the paper's. Absolute returns need not
match (this project's sparse thresholds are its own, SPEC section 4); the ordering is what is checked.

Steps default to the paper's (MPE 2M, MuJoCo 5M env steps per seed); --steps overrides them for a shorter
check, and --set / --smoke pass settings through to every cell.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: import this checkout's `envs`, `cpig_jax`, `experiments`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpig_jax import run as run_cli  # noqa: E402

# SPEC section 5, Table I (sparse rewards, 5 seeds): algo -> final return.
TABLE1 = {
    "navigation": {"cpig": 19.3, "hatd3": 8.9, "hasac": 10.4, "mappo": 4.2},
    "reference": {"cpig": 18.1, "hatd3": 10.4, "hasac": 10.2, "mappo": 3.3},
    "reacher4_2x1": {"cpig": 50.0, "hatd3": 36.8, "hasac": 38.9, "mappo": 24.4},
    "halfcheetah_2x3": {"cpig": 965.0, "hatd3": 805.0, "hasac": 801.2, "mappo": 703.7},
    "hopper_3x1": {"cpig": -4.8, "hatd3": -33.6, "hasac": -16.9, "mappo": -27.9},
    "halfcheetah_6x1": {"cpig": 704.3, "hatd3": 501.6, "hasac": 622.0, "mappo": 533.6},
}
PAPER_STEPS = {"navigation": 2_000_000, "reference": 2_000_000}  # MPE; MuJoCo tasks: 5M
MUJOCO_STEPS = 5_000_000
ABLATION_ALGOS = ("cpig", "cpig_wo_cp", "cpig_wo_ig", "cpig_wo_sr")
# SPEC section 5: CPIG covers 83% of the four targets during exploration vs 62% for HASAC.
REACHER_COVERAGE = {"cpig": 0.83, "hasac": 0.62}
# Tiny networks and loop for the CPU test (as tests/test_cli.py's TINY).
SMOKE_SET = [
    "warmup_steps=100",
    "batch_size=16",
    "buffer_size=2000",
    "actor_hidden=16",
    "actor_layers=2",
    "critic_hidden=16,16",
    "code_dim=4",
    "encoder_hidden=8",
    "decoder_hidden=8",
    "updates_per_step=1",
    "history_len=2",
]
SMOKE_FLAGS = ["--eval-every", "100", "--n-envs", "2", "--eval-episodes", "2"]


def cells(table: str, envs: list[str] | None, algos: list[str] | None) -> list[tuple[str, str]]:
    if table == "table1":
        env_list, algo_list = envs or list(TABLE1), algos or ["cpig", "hatd3", "hasac", "mappo"]
    elif table == "ablation":
        env_list, algo_list = envs or list(TABLE1), algos or list(ABLATION_ALGOS)
    elif table == "reacher":
        env_list, algo_list = envs or ["reacher4_2x1"], algos or list(REACHER_COVERAGE)
    else:
        raise ValueError(table)
    unknown = sorted(set(env_list) - set(TABLE1))
    if unknown:
        raise SystemExit(f"unknown env(s) {', '.join(unknown)}; Table I envs: {', '.join(TABLE1)}")
    return [(e, a) for e in env_list for a in algo_list]


def cell_steps(env: str, steps: int | None) -> int:
    return steps if steps is not None else PAPER_STEPS.get(env, MUJOCO_STEPS)


def read_summary(cell_dir: Path) -> dict | None:
    path = cell_dir / "summary.json"
    if not path.exists():
        return None
    return json.loads(path.read_text())


def cell_done(cell_dir: Path, steps: int) -> bool:
    summary = read_summary(cell_dir)
    if not summary or not summary.get("points"):
        return False
    return min(p["final_step"] for p in summary["points"]) >= steps


def run_cell(cell_dir: Path, env: str, algo: str, steps: int, args) -> int:
    if cell_done(cell_dir, steps):
        print(f"[skip] {cell_dir.name}: done", flush=True)
        return 0
    if (cell_dir / "config.json").exists():
        argv = ["--resume", str(cell_dir), "--steps", str(steps)]
        print(f"[resume] {cell_dir.name} to {steps} steps", flush=True)
    else:
        argv = ["--env", env, "--reward", args.reward, "--algo", algo, "--seeds", str(args.seeds)]
        argv += ["--steps", str(steps), "--out", str(cell_dir)]
        if args.smoke:
            argv += SMOKE_FLAGS
            for item in SMOKE_SET:
                argv += ["--set", item]
        for item in args.set:
            argv += ["--set", item]
        print(f"[run] {cell_dir.name}: python -m cpig_jax.run {' '.join(argv)}", flush=True)
    return run_cli.main(argv)


def final_metric(cell_dir: Path, column: str) -> tuple[float, float, int] | None:
    """Mean and std over seeds of `column` at the last evaluation, and that step (from metrics.csv)."""
    path = cell_dir / "metrics.csv"
    if not path.exists():
        return None
    _, rows = run_cli.outputs.read_rows(path)
    if not rows:
        return None
    last = max(r["step"] for r in rows)
    values = np.array([r[column] for r in rows if r["step"] == last and column in r], float)
    if values.size == 0:
        return None
    return float(np.mean(values)), float(np.std(values)), int(last)


def ordering(measured: dict[str, float], paper: dict[str, float]) -> str:
    common = [a for a in paper if a in measured and np.isfinite(measured[a])]
    if len(common) < 2:
        return "-"
    ours = sorted(common, key=lambda a: -measured[a])
    theirs = sorted(common, key=lambda a: -paper[a])
    best = "best agrees" if ours[0] == theirs[0] else f"best differs (ours {ours[0]}, paper {theirs[0]})"
    return (
        f"{best}; ranking {' > '.join(ours)} ({'same' if ours == theirs else 'paper: ' + ' > '.join(theirs)})"
    )


def report(table: str, out: Path, cell_list: list[tuple[str, str]]) -> str:
    # Reacher: coverage during exploration, i.e. of the training episodes (the paper's 83% vs 62%).
    column = "train_coverage" if table == "reacher" else "eval_return"
    lines = [f"# {table}: final {column} (mean +- std over seeds) vs the paper", ""]
    lines += ["| env | algo | steps | ours | paper |", "|---|---|---:|---:|---:|"]
    by_env: dict[str, dict[str, float]] = {}
    for env, algo in cell_list:
        got = final_metric(out / table / f"{env}-{algo}", column)
        if table == "reacher":
            paper = REACHER_COVERAGE.get(algo)
        else:
            paper = TABLE1.get(env, {}).get(algo) if table == "table1" or algo == "cpig" else None
        paper_text = "-" if paper is None else f"{paper:g}"
        if got is None:
            lines.append(f"| {env} | {algo} | - | not run | {paper_text} |")
            continue
        mean, std, step = got
        by_env.setdefault(env, {})[algo] = mean
        lines.append(f"| {env} | {algo} | {step:,} | {mean:.2f} +- {std:.2f} | {paper_text} |")
    if table in ("table1", "reacher"):
        lines += ["", "| env | ordering vs the paper |", "|---|---|"]
        for env, measured in by_env.items():
            paper = REACHER_COVERAGE if table == "reacher" else TABLE1[env]
            lines.append(f"| {env} | {ordering(measured, paper)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=["table1", "ablation", "reacher", "table2"])
    p.add_argument("--envs", help=f"comma list (default: every env of the table): {', '.join(TABLE1)}")
    p.add_argument("--algos", help="comma list (default: the table's methods)")
    p.add_argument("--reward", default="sparse", choices=["sparse", "dense"])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, help="env steps per seed (default: the paper's, MPE 2M, MuJoCo 5M)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to every cell")
    p.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    p.add_argument(
        "--report-only", action="store_true", help="print the table from what is done; run nothing"
    )
    p.add_argument("--smoke", action="store_true", help="tiny networks and loop (CPU test)")
    args = p.parse_args(argv)
    if args.table == "table2":
        from experiments import bench_time

        bench_time.main(["--sections", "1", *(["--smoke"] if args.smoke else [])])
        return 0
    cell_list = cells(
        args.table,
        args.envs.split(",") if args.envs else None,
        args.algos.split(",") if args.algos else None,
    )
    if not args.report_only:
        for env, algo in cell_list:
            rc = run_cell(
                args.out / args.table / f"{env}-{algo}", env, algo, cell_steps(env, args.steps), args
            )
            if rc != 0:
                print(
                    f"[error] {env}-{algo} exited with {rc}; the table below shows what is done", flush=True
                )
                break
    text = report(args.table, args.out, cell_list)
    print(text)
    (args.out / f"{args.table}.md").parent.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.table}.md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
