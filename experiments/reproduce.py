"""Reproduce the paper's comparisons with one command each, resumably, and check them against the paper's
numbers (docs/reference.md §5).

    python experiments/reproduce.py table1     # sparse rewards, CPIG vs HATD3 / HASAC / MAPPO / CMAE, 5 seeds
    python experiments/reproduce.py ablation   # CPIG vs -w/o-CP / -w/o-IG / -w/o-SR, mask-probability sweep
    python experiments/reproduce.py reacher    # Reacher4 target coverage during exploration (Table I's cells)
    python experiments/reproduce.py table2     # timings: runs `experiments/bench.py time` section 1
    python experiments/reproduce.py table1 --report-only   # tables and figures from the committed results
    python experiments/reproduce.py all --report-only      # every table's, and all of RESULTS.md's sections

Each cell (one task x reward x algorithm, all seeds vmapped in one `python -m cpig_jax.run`) lives in
`<out>/<table>/<task>-<reward>-<algo>/`, with `<out>` = experiments/results/reproduce (--scale paper) or
experiments/results/reproduce_cpu (--scale cpu). Up to --parallel cells run side by side as subprocesses,
each logging to `<cell>/log.txt`. A finished cell keeps only its small outputs (metrics.csv, summary.json,
config.json, curve.png, log.txt and cell.json: command, device, date, wall time, scale); its checkpoints are
deleted. An unfinished cell (stopped by --budget-s or a signal) keeps its checkpoints (ignored by git) and
is resumed by running the same command again; finished cells are skipped.

A cell can be made in seed parts, one command each (seeds are independent: each seed's root key is
`jax.random.key(seed)` whatever runs beside it, `trainer.seed_keys`): `--first-seed S --seeds N` runs seeds
S..S+N-1 into `<cell>/seeds_S-E/` and, once it is done, merges them into the cell (metrics.csv with every
part's rows, summary.json and curve.png over all of them, config.json, cell.json with each part's
session); the part folder keeps its own config.json, summary.json and log.txt. A part whose seeds the cell
already holds is skipped; parts must share every setting but the seeds (else the merge refuses). A cell
whose parts reached different steps is summarised, reported and plotted up to the last step all its seeds
reached (`outputs.reached_by_every_seed`); a seed short of the cell's steps does not count as held.

When the cells are done (or with --report-only), the table's markdown (experiments/reproduce_report.py) is
printed, written to `<out>/<table>.md` with one figure per task in `<out>/<table>/`, and, for the default
--out, put between the table's marker comments in the repository's RESULTS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

if __package__ in (None, ""):  # `python experiments/reproduce.py`: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpig_jax.algos import registry  # noqa: E402
from cpig_jax.core.settings import ConfigError  # noqa: E402
from cpig_jax.runs.spec import config_from_json, config_to_json, own_keys  # noqa: E402
from envs import returns  # noqa: E402
from experiments import reproduce_report as rr  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS_MD = REPO / "RESULTS.md"
TABLE1 = rr.TABLE1
MPE_TASKS = ("navigation", "reference")
SMALL_FILES = ("metrics.csv", "summary.json", "config.json", "curve.png", "log.txt", "cell.json")
# Cells that are not one algo with its defaults: label -> (algo, extra run flags).
VARIANTS = {
    "cpig_mask_sweep": ("cpig", ["--sweep", "mask_keep_prob=0.2,0.8"]),  # both readings of p = 0.2
    "cpig_train_select": ("cpig", ["--set", "train_candidates=50"]),  # critic selection while exploring too
    # the exploration table's options (reproduce_report.EXPLORATION_VARIANTS)
    "cpig_nstep5": ("cpig", ["--set", "n_step=5"]),
    "cpig_noise0.3": ("cpig", ["--set", "exploration_noise=0.3"]),
    "cpig_nstep5_noise0.3": ("cpig", ["--set", "n_step=5", "--set", "exploration_noise=0.3"]),
    # which part of CPIG keeps it from exploring like HATD3 at HATD3's n-step target: the consistency
    # policy (w/o-CP: a deterministic tanh MLP) or the intention guidance (w/o-IG)
    "cpig_wo_cp_nstep5": ("cpig_wo_cp", ["--set", "n_step=5"]),
    "cpig_wo_ig_nstep5": ("cpig_wo_ig", ["--set", "n_step=5"]),
    # a LayerNorm in every hidden critic layer, against the critic divergence at one update per env step
    "cpig_critic_ln": ("cpig", ["--set", "critic_layer_norm=true"]),
}
DEFAULT_CELL_S = 60.0  # with --budget-s: a cell's expected time until one has finished (startup + compile)
DEFAULT_GRACE_S = 60.0  # with --budget-s: running cells get SIGTERM this long before the budget ends
# Tiny networks and loop for the CPU tests (as tests/cli/test_cli.py's TINY).
SMOKE_SET = {
    "warmup_steps": "100",
    "batch_size": "16",
    "buffer_size": "2000",
    "actor_hidden": "16",
    "actor_layers": "2",
    "critic_hidden": "16,16",
    "code_dim": "4",
    "encoder_hidden": "8",
    "decoder_hidden": "8",
    "harl_hidden": "16,16",
    "mappo_hidden": "16,16",
    "mat_n_embd": "8",
    "cmaven_hidden": "16,16",
    "cmaven_cem_samples": "8",
    "cmaven_cem_elites": "2",
    "updates_per_step": "1",
    "history_len": "2",
}
SMOKE_FLAGS = {"--eval-every": "100", "--n-envs": "2", "--eval-episodes": "2"}


TABLES = ("table1", "ablation", "reacher", "exploration")


@dataclasses.dataclass(frozen=True)
class Scale:
    """A results set: a protocol (the paper's, or the CPU-scale fallback: small networks, the same
    update-to-data ratio), the sparse MPE reward its cells ran, and where they live."""

    name: str
    protocol: str  # "paper" | "cpu"
    out: Path  # default results root
    seeds: int
    label: str  # prefixed to every title ("" for the paper's protocol on the current reward)
    # env options every MPE sparse cell runs with, over the env's defaults ({}: the calibrated defaults)
    mpe_sparse: dict = dataclasses.field(default_factory=dict)
    tasks: tuple[str, ...] | None = None  # the tasks this set holds (None: every Table I task)
    tables: tuple[str, ...] = TABLES  # the tables it holds cells of

    def layout(self, table: str, out: Path, reward: str, return_scale: str, link_root: str = "") -> rr.Layout:
        options = {task: self.reward_options(task, reward) for task in MPE_TASKS}
        return rr.Layout(out, table, reward, self.label, link_root, return_scale, options)

    def own_cells(self, table: str) -> list[tuple[str, str]]:
        """The (task, algo) cells of `table` this set holds, in the table's order."""
        if table not in self.tables:
            return []
        return [c for c in cells(table, None, None) if self.tasks is None or c[0] in self.tasks]

    def steps(self, task: str) -> int:
        if self.protocol == "cpu":
            return CPU_STEPS
        return 2_000_000 if task in MPE_TASKS else 5_000_000

    def reward_options(self, task: str, reward: str) -> dict:
        """The env options of a cell's sparse reward, written out in full (the env's defaults, then the
        set's), so every cell's config.json states the reward definition it ran."""
        if reward != "sparse" or task not in MPE_TASKS:
            return {}
        import envs

        keys = MPE_REWARD_KEYS[task]
        defaults = envs.env_options(task)
        return {k: self.mpe_sparse.get(k, defaults[k]) for k in keys}

    def settings(self, task: str, algo: str) -> tuple[dict[str, str], dict[str, str]]:
        """(flags, --set items) this protocol gives a cell, on top of the paper's config for its env."""
        if self.protocol == "paper":
            return {}, {}
        sets = own_keys(algo, CPU_SET)  # each method's own width keys (the CLI refuses another's)
        flags = {} if task in MPE_TASKS else dict(CPU_MUJOCO_EVAL)
        if not registry.get(algo).on_policy:  # off-policy: the same env steps per gradient update for all
            flags["--n-envs"] = str(CPU_N_ENVS)
            sets.update(CPU_OFF_POLICY_SET)
        if algo == "cmae":  # exploration decays over the first half of the run, as at paper scale
            sets["cmae_explore_decay_steps"] = str(CPU_STEPS // 2)
        return flags, sets


# The options that define each MPE task's sparse reward (envs/mpe; calibrated by
# experiments/calibrate_sparse.py).
MPE_REWARD_KEYS = {
    "navigation": ("sparse_credit", "cover_radius"),
    "reference": ("sparse_credit", "goal_radius"),
}
# The sparse MPE reward before calibration: every target within 0.1 (no method ever earned it).
OLD_MPE_SPARSE = {"cover_radius": 0.1, "goal_radius": 0.1}
# CPU-scale protocol: 64-wide networks for every method; every off-policy method makes CPU_UPDATES gradient
# updates per iteration of CPU_N_ENVS env steps (one update per 5 env steps), batch 256, 100k-step buffer;
# MAPPO keeps its own rollout settings (on-policy). MPE keeps the paper's evaluation (every 1000 steps, 20
# episodes); MuJoCo evaluates every 5000 steps with 20 episodes (the paper's 10000 x 40 gives 10 points).
CPU_STEPS = 100_000
CPU_N_ENVS = 10
CPU_UPDATES = 2
CPU_SET = {
    "actor_hidden": "64",
    "critic_hidden": "64,64,64",
    "encoder_hidden": "64",
    "decoder_hidden": "64,64",
    "harl_hidden": "64,64",
    "mappo_hidden": "64,64",
    "cmaven_hidden": "64,64",
}
CPU_OFF_POLICY_SET = {
    "updates_per_step": str(CPU_UPDATES),
    "batch_size": "256",
    "buffer_size": str(CPU_STEPS),
    "warmup_steps": "5000",
}
CPU_MUJOCO_EVAL = {"--eval-every": "5000", "--eval-episodes": "20"}
OLD_LABEL = "old sparse MPE reward (every target within 0.1)"
SCALES = {
    "paper": Scale("paper", "paper", REPO / "experiments/results/reproduce", seeds=5, label=""),
    "cpu": Scale("cpu", "cpu", REPO / "experiments/results/reproduce_cpu", seeds=3, label="CPU-scale"),
    # The cells made on the sparse MPE reward before its calibration, kept and labelled as such.
    "paper-r0.1": Scale(
        "paper-r0.1",
        "paper",
        REPO / "experiments/results/reproduce_r0.1",
        seeds=5,
        label=OLD_LABEL,
        mpe_sparse=OLD_MPE_SPARSE,
        tasks=MPE_TASKS,
        tables=("table1",),
    ),
    "cpu-r0.1": Scale(
        "cpu-r0.1",
        "cpu",
        REPO / "experiments/results/reproduce_cpu_r0.1",
        seeds=3,
        label=f"CPU-scale, {OLD_LABEL}",
        mpe_sparse=OLD_MPE_SPARSE,
        tasks=MPE_TASKS,
        tables=("table1", "ablation"),
    ),
}


def cells(table: str, envs: list[str] | None, algos: list[str] | None) -> list[tuple[str, str]]:
    """(task, cell algo label) of a table, in the table's order."""
    if table == "table1":
        env_list, for_task = envs or list(TABLE1), lambda e: rr.TABLE1_ALGOS
    elif table == "ablation":
        env_list, for_task = envs or list(TABLE1), lambda e: rr.ABLATION_ALGOS
    elif table == "exploration":  # each task has its own variants
        env_list = envs or list(rr.EXPLORATION_VARIANTS)
        for_task = lambda e: (*rr.EXPLORATION_BASELINES, *rr.EXPLORATION_VARIANTS.get(e, ()))
    elif table == "reacher":
        env_list, for_task = envs or ["reacher4_2x1"], lambda e: rr.TABLE1_PAPER_ALGOS
    else:
        raise ValueError(table)
    unknown = sorted(set(env_list) - set(TABLE1))
    if unknown:
        raise SystemExit(f"unknown env(s) {', '.join(unknown)}; Table I envs: {', '.join(TABLE1)}")
    if algos:  # in the order given (device_run puts the slow cells first), each task's own methods only
        known = {a for e in env_list for a in for_task(e)}
        stray = [a for a in algos if a not in known]
        if stray:
            raise SystemExit(
                f"{', '.join(stray)}: not a method of the {table} table on {', '.join(env_list)}; "
                f"its methods: {', '.join(sorted(known))}"
            )
    return [(e, a) for e in env_list for a in (algos or for_task(e)) if a in for_task(e)]


@dataclasses.dataclass
class Cell:
    table: str
    task: str
    algo: str  # the cell's label: an algo or a VARIANTS key
    reward: str
    steps: int
    dir: Path
    action: str = ""  # skip | resume | fresh | stale | budget
    argv: list[str] = dataclasses.field(default_factory=list)
    status: str = "pending"
    wall_s: float = 0.0
    whole: Path | None = None  # a seed part's cell (its dir is <whole>/seeds_S-E); None: the whole cell
    first_seed: int | None = None

    @property
    def name(self) -> str:
        return f"{self.whole.name}/{self.dir.name}" if self.whole else self.dir.name


def read_summary(cell_dir: Path) -> dict | None:
    path = cell_dir / "summary.json"
    return json.loads(path.read_text()) if path.exists() else None


def done_step(cell_dir: Path) -> int | None:
    """The env step every sweep point of the cell reached, from its summary.json."""
    summary = read_summary(cell_dir)
    if not summary or not summary.get("points"):
        return None
    return min(p["final_step"] for p in summary["points"])


def has_checkpoint(cell_dir: Path) -> bool:
    ckpt = cell_dir / "checkpoints"
    return ckpt.is_dir() and any(p.is_dir() and p.name.startswith("step_") for p in ckpt.iterdir())


def arg_path(path: Path) -> str:
    """A cell's directory as its command gives it: relative to the repository (the cells' working
    directory) when inside it, so a recorded command works in any checkout."""
    try:
        return str(path.relative_to(REPO))
    except ValueError:
        return str(path)


def fresh_argv(cell: Cell, scale: Scale, args: argparse.Namespace) -> list[str]:
    algo, extra = VARIANTS.get(cell.algo, (cell.algo, []))
    argv = ["--env", cell.task, "--reward", cell.reward, "--algo", algo, "--seeds", str(args.seeds)]
    if cell.first_seed is not None:
        argv += ["--seed", str(cell.first_seed)]
    argv += ["--steps", str(cell.steps), "--out", arg_path(cell.dir)]
    flags, sets = scale.settings(cell.task, algo)
    options = scale.reward_options(cell.task, cell.reward)
    if options:
        sets["env_options"] = json.dumps(options, sort_keys=True)
    if args.smoke:
        flags, sets = {**flags, **SMOKE_FLAGS}, {**sets, **own_keys(algo, SMOKE_SET)}
    for item in args.set:
        key, _, value = item.partition("=")
        sets[key.strip()] = value.strip()
    for flag, value in flags.items():
        argv += [flag, value]
    for key, value in sets.items():
        argv += ["--set", f"{key}={value}"]
    return argv + extra


def plan_cell(cell: Cell, scale: Scale, args: argparse.Namespace) -> Cell:
    """Decide what a cell needs: skip (done), resume (checkpoint), fresh, or stale (done, fewer steps)."""
    reached = done_step(cell.dir)
    if reached is not None and reached >= cell.steps:
        cell.action, cell.status = "skip", "done"
        if not args.keep_checkpoints:
            shutil.rmtree(cell.dir / "checkpoints", ignore_errors=True)
    elif (cell.dir / "config.json").exists() and has_checkpoint(cell.dir):
        cell.action, cell.argv = "resume", ["--resume", arg_path(cell.dir), "--steps", str(cell.steps)]
    elif reached is not None:
        cell.action = "stale"
        cell.status = (
            f"stale: finished at step {reached:,} < {cell.steps:,} and its checkpoint was removed; "
            f"move {cell.dir} away to rerun it"
        )
    else:  # new, or stopped before its first checkpoint: start (again) from scratch
        if cell.dir.exists():
            shutil.rmtree(cell.dir)
        cell.action, cell.argv = "fresh", fresh_argv(cell, scale, args)
    return cell


def part_dir(whole: Path, first_seed: int, n_seeds: int) -> Path:
    return whole / f"seeds_{first_seed}-{first_seed + n_seeds - 1}"


def seeds_reached(rows: list[dict]) -> dict[int, int]:
    """seed -> the last step it reached in every sweep point of `rows` (0 where a point lacks it)."""
    from cpig_jax.runs import outputs

    points = [
        outputs.last_step_by_seed(g) for g in outputs.group_by_point(rows, rr.sweep_keys_of(rows)).values()
    ]
    return {seed: min(p.get(seed, 0) for p in points) for seed in sorted({s for p in points for s in p})}


def merged_seeds(whole: Path, steps: int) -> set[int]:
    """The seeds a cell holds at `steps` or more, in every sweep point (its metrics.csv: a part stopped short
    leaves its seeds out, the other parts' seeds stay in)."""
    rows = rr.read_cell(whole, every_step=True)
    return set() if rows is None else {seed for seed, last in seeds_reached(rows).items() if last >= steps}


def plan_part(cell: Cell, scale: Scale, args: argparse.Namespace) -> Cell:
    """A seed part: skip it when its cell holds its seeds, refuse seeds the cell holds in part, else plan
    its own folder as a cell (skip, resume, fresh, stale); a part done but not merged is merged now."""
    wanted = set(range(cell.first_seed, cell.first_seed + args.seeds))
    held = merged_seeds(cell.whole, cell.steps)
    if wanted <= held:
        cell.action, cell.status = "skip", "done (its seeds are in the cell)"
        return cell
    if wanted & held:
        cell.action = "stale"
        cell.status = (
            f"refused: the cell already holds seed(s) {', '.join(map(str, sorted(wanted & held)))}; "
            f"it has {', '.join(map(str, sorted(held)))}"
        )
        return cell
    if has_checkpoint(cell.whole):
        cell.action = "stale"
        cell.status = (
            f"refused: {cell.whole} is an unfinished run of the whole cell; resume it without --first-seed"
        )
        return cell
    config = cell.whole / "config.json"
    if config.exists() and "parts" not in json.loads(config.read_text()):
        cell.action = "stale"  # merging would replace its log.txt and sessions: parts extend part-made cells
        cell.status = f"refused: {cell.whole} was made in one run, not in seed parts; move it away first"
        return cell
    plan_cell(cell, scale, args)
    if cell.action == "skip" and (cell.dir / "metrics.csv").exists():
        merge_part(cell, scale)
    return cell


def merge_part(part: Cell, scale: Scale) -> None:
    """Merge a finished seed part into its cell: metrics.csv (the cell's rows of other seeds + the part's),
    summary.json and curve.png over them all, config.json (the seeds, each part's command, device and
    versions), cell.json (every part's sessions) and a log.txt naming the parts' logs. The part's
    metrics.csv and curve.png are then removed (the cell holds its rows: each row stored once)."""
    from cpig_jax.runs import outputs

    whole, src = part.whole, part.dir
    part_config = json.loads((src / "config.json").read_text())
    header, rows = outputs.read_rows(src / "metrics.csv")
    new_seeds = set(part_config["seeds"])
    if (whole / "metrics.csv").exists():
        whole_config = json.loads((whole / "config.json").read_text())
        # Both through the current Config: a field the older one lacks (added since) counts at its default,
        # the behaviour it was added with (e.g. matmul_precision "default": the same programs as before it).
        try:
            mine, theirs = (
                config_to_json(config_from_json(c["config"])) for c in (part_config, whole_config)
            )
        except ConfigError as error:  # a key this version does not know: the cell or part is another's
            raise SystemExit(f"{src}: cannot merge into {whole}: {error}") from None
        # the seeds differ by design; the update loop's unroll runs the same updates (a speed setting)
        same_run = ("seed", "n_seeds", "update_unroll")
        differ = sorted(k for k in {*mine, *theirs} if k not in same_run and mine.get(k) != theirs.get(k))
        if part_config.get("sweep") != whole_config.get("sweep"):
            differ.append("the sweep grid")
        old_header, old_rows = outputs.read_rows(whole / "metrics.csv")
        if old_header != header:
            differ.append("the metrics.csv columns")
        if differ:
            raise SystemExit(
                f"{src}: cannot merge into {whole}: the part differs from the cell in {', '.join(differ)}; "
                "move one of them away"
            )
        split = [
            q["seeds"]
            for q in whole_config.get("parts", [])
            if set(q["seeds"]) & new_seeds and not set(q["seeds"]) <= new_seeds
        ]
        if split:  # its other seeds' rows would stay without the part that made them
            raise SystemExit(
                f"{src}: cannot merge into {whole}: it reruns part of the seeds of the part(s) "
                f"{', '.join(f'{q[0]}-{q[-1]}' for q in split)}; rerun all of a part's seeds"
            )
        rows = [r for r in old_rows if r["seed"] not in new_seeds] + rows
        parts = [q for q in whole_config.get("parts", []) if not set(q["seeds"]) & new_seeds]
    else:
        whole_config, parts = part_config, []
    sweep_keys = rr.sweep_keys_of(rows)
    rows.sort(key=lambda r: (r["step"], *(r[k] for k in sweep_keys), r["seed"]))
    seeds = sorted({r["seed"] for r in rows})
    parts = sorted(
        [*parts, {k: part_config.get(k) for k in ("seeds", "command", "created", "device", "versions")}],
        key=lambda q: q["seeds"][0],
    )
    runs = {json.dumps(r, sort_keys=True): r for c in (whole_config, part_config) for r in c.get("runs", [])}
    merged = {
        **whole_config,
        "config": {**whole_config["config"], "seed": seeds[0], "n_seeds": len(seeds)},
        "seeds": seeds,
        "runs": sorted(runs.values(), key=lambda r: (*(r.get(k, 0) for k in sweep_keys), r["seed"])),
        "command": parts[0]["command"],
        "parts": parts,
    }
    outputs.MetricsCSV(whole / "metrics.csv", header).rewrite(rows)
    outputs.write_json(whole / "summary.json", outputs.summarize(rows, sweep_keys))
    outputs.write_json(whole / "config.json", merged)
    outputs.plot_curve(rows, sweep_keys, whole / "curve.png", curve_title(part, scale))
    part_dirs = [part_dir(whole, q["seeds"][0], len(q["seeds"])) for q in parts]
    logs = "\n".join(
        f"seeds {q['seeds'][0]}-{q['seeds'][-1]}: {d.name}/log.txt"
        for q, d in zip(parts, part_dirs, strict=True)
    )
    (whole / "log.txt").write_text(f"This cell was made in seed parts; each part's log:\n{logs}\n")
    short = {seed: last for seed, last in seeds_reached(rows).items() if last < part.steps}
    write_whole_cell_json(part, scale, part_dirs, seeds, short)
    for name in ("metrics.csv", "curve.png"):
        (src / name).unlink(missing_ok=True)
    print(f"[merge] {part.name} -> {whole.name}: seeds {', '.join(map(str, seeds))}", flush=True)


def write_whole_cell_json(
    part: Cell, scale: Scale, part_dirs: list[Path], seeds: list[int], short: dict[int, int]
) -> None:
    """The cell's cell.json from its parts': every part's sessions (each with its seeds), one device line; its
    status names the seeds that stopped short of the cell's steps (`short`: seed -> its last step)."""
    from cpig_jax.runs import outputs

    found = [d for d in part_dirs if (d / "cell.json").exists()]
    records = [json.loads((d / "cell.json").read_text()) for d in found]
    sessions = [
        {**s, "seeds": json.loads((d / "config.json").read_text())["seeds"]}
        for d, r in zip(found, records, strict=True)
        for s in r.get("sessions", [])
    ]
    devices = list(dict.fromkeys(r["device"] for r in records))
    n = scale.seeds
    record = {
        **records[0],
        "cell": part.whole.name,
        "status": "; ".join(
            [
                "done" if len(seeds) >= n and not short else f"{len(seeds)} of {n} seeds",
                *(
                    f"seed(s) {', '.join(str(s) for s, last in short.items() if last == step)} stopped at "
                    f"step {step:,} of {part.steps:,}"
                    for step in sorted(set(short.values()))
                ),
            ]
        ),
        "seeds": seeds,
        "device": "; ".join(devices),
        "platform": "; ".join(dict.fromkeys(r["platform"] for r in records)),
        "device_kind": "; ".join(dict.fromkeys(r["device_kind"] for r in records)),
        "wall_s": round(sum(s["wall_s"] for s in sessions), 1),
        "sessions": sessions,
    }
    outputs.write_json(part.whole / "cell.json", record)


def probe_device() -> dict[str, str]:
    """platform and device_kind of jax.devices()[0], as the cells see them (a subprocess: the parent never
    holds accelerator memory)."""
    code = "import jax; d = jax.devices()[0]; print(d.platform); print(d.device_kind)"
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300, check=True
        ).stdout.split("\n")
        return {"platform": out[0], "device_kind": out[1]}
    except (subprocess.SubprocessError, IndexError) as err:
        return {"platform": "unknown", "device_kind": f"probe failed ({err})"}


def cell_env(parallel: int) -> dict[str, str]:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }
    if parallel > 1:  # share one accelerator: no preallocation, at most 1/K of its memory each
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{int(1000 / parallel) / 1000:.3f}")
    return env


class Running:
    """One cell's subprocess; its merged stdout/stderr go to <cell>/log.txt.

    The log file is created only once the run has written its config.json (run.py refuses a non-empty new
    --out directory); the lines before that are held in memory until then.
    """

    def __init__(self, cell: Cell, env: dict[str, str]):
        self.cell, self.t0, self.signalled, self.signalled_at = cell, time.monotonic(), 0, 0.0
        self.command = [sys.executable, "-m", "cpig_jax.run", *cell.argv]
        self.proc = subprocess.Popen(
            self.command,
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # signals reach it only through this parent, exactly once each
        )
        self.started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        self.pending = [f"[reproduce {self.started}] python -m cpig_jax.run {' '.join(cell.argv)}\n".encode()]
        self.pump = threading.Thread(target=self._pump, daemon=True)
        self.pump.start()

    def _pump(self) -> None:
        log = None
        for line in iter(self.proc.stdout.readline, b""):
            if log is None:
                self.pending.append(line)
                if (self.cell.dir / "config.json").exists():
                    log = self._open_log()
            else:
                log.write(line)
                log.flush()
        if log is None:
            log = self._open_log()
        log.close()

    def _open_log(self):
        self.cell.dir.mkdir(parents=True, exist_ok=True)
        log = open(self.cell.dir / "log.txt", "ab")
        log.writelines(self.pending)
        log.flush()
        return log

    def signal(self) -> None:
        """SIGTERM: the run finishes its chunk, checkpoints and exits 143; a second one aborts it."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.signalled, self.signalled_at = self.signalled + 1, time.monotonic()

    def finish(self) -> int:
        rc = self.proc.wait()
        self.pump.join()
        self.cell.wall_s = time.monotonic() - self.t0
        return rc


def write_cell_json(cell: Cell, scale: Scale, run: Running, rc: int, device: dict, parent_argv: list[str]):
    path = cell.dir / "cell.json"
    if not cell.dir.is_dir():
        return
    previous = json.loads(path.read_text()) if path.exists() else {}
    session = {
        "command": ["python", "-m", "cpig_jax.run", *cell.argv],
        "reproduce_command": ["python", "experiments/reproduce.py", *parent_argv],
        **device,
        "date": run.started,  # UTC, when the session started
        "wall_s": round(cell.wall_s, 1),
        "exit_status": rc,
        "reached_step": last_step(cell.dir),
    }
    sessions = [*previous.get("sessions", []), session]
    config = json.loads((cell.dir / "config.json").read_text()) if (cell.dir / "config.json").exists() else {}
    record = {
        "table": cell.table,
        "cell": cell.name,
        "task": cell.task,
        "reward": cell.reward,
        "algo": cell.algo,
        "scale": scale.name,
        "scale_label": scale.label or "paper protocol",
        "steps": cell.steps,
        "status": cell.status,
        "command": sessions[0]["command"],
        "device": f"{session['platform']} ({session['device_kind']})",
        "platform": session["platform"],
        "device_kind": session["device_kind"],
        # the evaluation's action selection (docs/reference.md §1.6), when this version of the config has it
        "eval_candidates": config.get("config", {}).get("eval_candidates"),
        "date": sessions[0]["date"],
        "wall_s": round(sum(s["wall_s"] for s in sessions), 1),
        "sessions": sessions,
    }
    from cpig_jax.runs import outputs

    outputs.write_json(path, record)


def last_step(cell_dir: Path) -> int | None:
    rows = rr.read_cell(cell_dir)
    return None if rows is None else max(r["step"] for r in rows)


def after_cell(cell: Cell, scale: Scale, run: Running, rc: int, device: dict, args, parent_argv) -> None:
    if rc == 0:
        cell.status = "done"
        if not args.keep_checkpoints:
            shutil.rmtree(cell.dir / "checkpoints", ignore_errors=True)
        if scale.label and cell.whole is None:  # a part's curve is replotted over the whole cell by the merge
            relabel_curve(cell, scale)
    elif rc in (130, 143) or rc < 0:  # stopped by a signal: resumable from its last checkpoint
        cell.status = f"stopped at step {last_step(cell.dir) or 0:,} (resumable)"
    else:
        cell.status = f"failed (exit {rc}; see {cell.dir / 'log.txt'})"
    write_cell_json(cell, scale, run, rc, device, parent_argv)
    if rc == 0 and cell.whole is not None:
        merge_part(cell, scale)


def relabel_curve(cell: Cell, scale: Scale) -> None:
    """A CPU-scale cell's curve.png carries the label in its title, like every figure of that protocol."""
    from cpig_jax.runs import outputs

    rows = rr.read_cell(cell.dir)
    if rows:
        outputs.plot_curve(rows, rr.sweep_keys_of(rows), cell.dir / "curve.png", curve_title(cell, scale))


def curve_title(cell: Cell, scale: Scale) -> str:
    """A cell's curve.png title: task, reward, method, after the results set's label if it has one."""
    title = f"{cell.task} ({cell.reward}), {cell.algo}"
    return f"{scale.label}: {title}" if scale.label else title


class Stop:
    """SIGINT/SIGTERM to this parent: launch nothing more and pass SIGTERM on to the running cells."""

    def __init__(self):
        self.requested = False
        self.running: list[Running] = []

    def handle(self, signum, frame) -> None:
        self.requested = True
        print(f"\n{signal.Signals(signum).name}: stopping the running cells (they checkpoint)", flush=True)
        for run in self.running:
            run.signal()


def run_cells(todo: list[Cell], scale: Scale, args: argparse.Namespace, parent_argv: list[str]) -> None:
    """Up to args.parallel cells at once; with a budget, stop launching when one cannot fit and stop the
    running ones (SIGTERM, so they checkpoint) grace_s before it ends."""
    pending, stop, device, finished_walls = list(todo), Stop(), None, []
    t0, env = time.monotonic(), cell_env(args.parallel)
    deadline = t0 + args.budget_s if args.budget_s else None
    previous = [signal.signal(s, stop.handle) for s in (signal.SIGINT, signal.SIGTERM)]
    try:
        while pending or stop.running:
            now = time.monotonic()
            if stop.requested:
                for cell in pending:
                    cell.status = "not started (stopped by a signal)"
                pending.clear()
            while pending and len(stop.running) < args.parallel:
                need = args.cell_s or max(finished_walls, default=DEFAULT_CELL_S)
                if deadline is not None and deadline - args.grace_s - now < need:
                    left = max(0.0, deadline - now)
                    for cell in pending:
                        cell.action = "budget"
                        cell.status = f"not started: needs ~{need:.0f} s, {left:.0f} s of --budget-s left"
                        print(f"[budget] {cell.name}: {cell.status}", flush=True)
                    pending.clear()
                    break
                device = device or probe_device()
                cell = pending.pop(0)
                print(
                    f"[{cell.action}] {cell.name}: python -m cpig_jax.run {' '.join(cell.argv)}", flush=True
                )
                stop.running.append(Running(cell, env))
            if deadline is not None:
                stop_due(stop.running, deadline, args.grace_s, now)
            for run in [r for r in stop.running if r.proc.poll() is not None]:
                stop.running.remove(run)
                rc = run.finish()
                after_cell(run.cell, scale, run, rc, device, args, parent_argv)
                if rc == 0:
                    finished_walls.append(run.cell.wall_s)
                print(f"[{run.cell.status.split(' ')[0]}] {run.cell.name}: {run.cell.status}", flush=True)
            time.sleep(0.2)
    finally:
        for sig, handler in zip((signal.SIGINT, signal.SIGTERM), previous, strict=True):
            signal.signal(sig, handler)


def stop_due(running: list[Running], deadline: float, grace_s: float, now: float) -> None:
    """SIGTERM each running cell grace_s before the deadline (again at the deadline, which aborts it).

    A new run installs its signal handler before it writes config.json, so the first signal waits for that
    file (until the deadline): an earlier one would kill it before it could save anything.
    """
    for run in running:
        if run.signalled == 0 and now >= deadline - grace_s:
            if now >= deadline or (run.cell.dir / "config.json").exists():
                print(f"[budget] {run.cell.name}: time is up, SIGTERM (it checkpoints)", flush=True)
                run.signal()
        elif run.signalled == 1 and now >= max(deadline, run.signalled_at + 5.0):
            run.signal()


def summary_table(cell_list: list[Cell]) -> str:
    lines = ["| cell | status | wall s | log |", "|---|---|---:|---|"]
    for cell in cell_list:
        log = cell.dir / "log.txt"
        wall = f"{cell.wall_s:.0f}" if cell.wall_s else "-"
        lines.append(f"| {cell.name} | {cell.status} | {wall} | {log if log.exists() else '-'} |")
    return "\n".join(lines)


def report_cells(table: str, scale: Scale, selected: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """The set's own cells of the table, then any other selected ones: the written report always covers
    the table."""
    own = scale.own_cells(table)
    return own + [c for c in selected if c not in own]


def write_report(
    table: str, scale: Scale, out: Path, cell_list, reward: str, update_results: bool, return_scale: str
) -> str:
    """<out>/<table>.md and the figures; the RESULTS.md section when `update_results`."""
    text = rr.report(scale.layout(table, out, reward, return_scale), cell_list)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{table}.md").write_text(text)
    if update_results and RESULTS_MD.exists():
        body = results_section(table, scale, out, reward)
        name = rr.section_name(table, scale.name)
        RESULTS_MD.write_text(rr.replace_section(RESULTS_MD.read_text(), name, body))
    return text


def results_section(table: str, scale: Scale, out: Path | None = None, reward: str = "sparse") -> str:
    """A table's RESULTS.md section (on the paper's return scale): the set's own cells, figure links
    relative to the repository root."""
    out = out or scale.out
    link_root = f"{out.resolve().relative_to(REPO)}/"
    layout = scale.layout(table, out, reward, "paper", link_root)
    return rr.report(layout, scale.own_cells(table), write_figures=False)


def results_sections() -> list[tuple[str, Scale, str]]:
    """(section name, results set, table) of every generated section of RESULTS.md."""
    return [(rr.section_name(t, s.name), s, t) for s in SCALES.values() for t in s.tables]


def refresh_results_md(path: Path = RESULTS_MD) -> None:
    """Every generated section of RESULTS.md from the committed results; the hand-written text stays."""
    text = path.read_text()
    for name, scale, table in results_sections():
        text = rr.replace_section(text, name, results_section(table, scale))
    path.write_text(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("table", choices=[*TABLES, "table2", "all"], help="all: every table's report (with --report-only)")
    a("--envs", help=f"comma list (default: every env of the table): {', '.join(TABLE1)}")
    a("--algos", help="comma list (default: the table's methods)")
    a("--reward", default="sparse", choices=["sparse", "dense"])
    a(
        "--scale",
        default="paper",
        choices=list(SCALES),
        help="paper: the paper's protocol; cpu: CPU-scale; *-r0.1: the same on the old sparse MPE reward",
    )
    a(
        "--return-scale",
        default="paper",
        choices=list(returns.RETURN_SCALES),
        help="the scale of the report's returns (envs/returns.py; RESULTS.md: paper)",
    )
    a("--seeds", type=int, help="seeds per cell (default: 5 paper, 3 cpu)")
    a(
        "--first-seed",
        type=int,
        metavar="S",
        help="seeds S..S+seeds-1 as a part of each cell (<cell>/seeds_S-E/), merged into it when done",
    )
    a(
        "--steps",
        type=int,
        help="env steps per seed for every cell (default: paper 2M MPE / 5M MuJoCo; cpu 100k)",
    )
    a("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to every new cell")
    a("--out", type=Path, help="results root (default: experiments/results/reproduce[_cpu])")
    a("--parallel", type=int, default=1, metavar="K", help="cells run side by side (default 1)")
    a("--budget-s", type=float, metavar="S", help="launch no cell that cannot fit in S seconds from now")
    a("--cell-s", type=float, metavar="S", help="with --budget-s: a cell's expected seconds")
    a("--grace-s", type=float, default=DEFAULT_GRACE_S, metavar="S", help="SIGTERM this long before the end")
    a("--keep-checkpoints", action="store_true", help="keep a finished cell's checkpoints (to extend it)")
    a(
        "--report-only",
        action="store_true",
        help="rebuild the table and figures from what is done; run nothing",
    )
    a("--no-results-md", action="store_true", help="do not update RESULTS.md")
    a("--smoke", action="store_true", help="tiny networks and loop (CPU test)")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.table == "table2":
        from experiments import bench

        bench.main(["time", "--sections", "1", *(["--smoke"] if args.smoke else [])])
        return 0
    if args.table == "all":
        if not args.report_only:
            raise SystemExit("all: only with --report-only (run the tables one at a time)")
        rest = [a for a in argv if a != "all"]
        return max(main([table, *rest]) for table in TABLES)
    if args.parallel < 1:
        raise SystemExit(f"--parallel={args.parallel}: must be >= 1")
    scale = SCALES[args.scale]
    if args.table not in scale.tables:
        tables = ", ".join(scale.tables)
        raise SystemExit(f"--scale {scale.name} holds no {args.table} cells; its tables: {tables}")
    out = (args.out or scale.out).resolve()  # the cells run with the repository as their working directory
    args.seeds = args.seeds or scale.seeds
    selected = cells(
        args.table,
        args.envs.split(",") if args.envs else None,
        args.algos.split(",") if args.algos else None,
    )
    selected = [c for c in selected if scale.tasks is None or c[0] in scale.tasks]
    if args.first_seed is not None and args.first_seed < 0:
        raise SystemExit(f"--first-seed={args.first_seed}: must be >= 0")
    cell_list = []
    for task, algo in selected:
        whole = rr.cell_path(out, args.table, task, args.reward, algo)
        cell = Cell(args.table, task, algo, args.reward, args.steps or scale.steps(task), whole)
        if args.first_seed is not None:  # a seed part, in its own folder of the cell
            cell.whole, cell.first_seed = whole, args.first_seed
            cell.dir = part_dir(whole, args.first_seed, args.seeds)
        cell_list.append(cell)
    failed = False
    if not args.report_only:
        for cell in cell_list:
            (plan_part if cell.whole else plan_cell)(cell, scale, args)
            if cell.action in ("skip", "stale"):
                print(f"[{cell.action}] {cell.name}: {cell.status}", flush=True)
        run_cells([c for c in cell_list if c.action in ("resume", "fresh")], scale, args, argv)
        print(summary_table(cell_list), flush=True)
        failed = any(c.status.startswith("failed") for c in cell_list)
    update = not args.no_results_md and args.out is None and args.reward == "sparse"
    update = update and args.return_scale == "paper" and args.table in scale.tables
    report_list = report_cells(args.table, scale, selected)
    print(write_report(args.table, scale, out, report_list, args.reward, update, args.return_scale))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
