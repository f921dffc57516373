"""One persistent JAX compilation cache for the whole test session, its subprocesses and xdist workers.

Many tests build trainers (and envs) whose jitted programs have the same HLO but are new Python closures,
so JAX's in-memory cache misses and XLA compiles them again; on CPU that is most of the suite's time. The
persistent cache is keyed on the HLO (plus jax/jaxlib versions, backend and compile options), so a
program compiled once anywhere in the session is loaded from disk afterwards, also by the `python -m ...`
subprocesses (they inherit JAX_COMPILATION_CACHE_DIR) and by the other pytest-xdist worker.

The directory is fresh for every session and removed at its end, so no result depends on what an earlier
session (or another checkout) compiled. To reuse one across sessions on purpose (local iteration), set
CPIG_TEST_JAX_CACHE_DIR to a directory of your choice; it is then kept.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import pytest

from tests import fast_compile

# LLVM optimisation level 1 instead of XLA's default for the CPU code of every test program (this process,
# xdist workers and subprocesses inherit XLA_FLAGS; set before any backend starts). Measured 2026-12-18 on
# the 2-core CI-class machine: tests/core/test_trainer.py 176 s -> 64 s (157 s -> 46 s of XLA compiling),
# CPIG's learning test 150 s -> 113 s. Level 0 compiles faster still but runs the learning tests 3.5x slower
# (525 s). Only code generation changes; the numbers stay within float32 rounding (the golden-metrics test
# passes). An XLA_FLAGS that already names the level (or the emitter flag below) wins.
OPT_FLAG = fast_compile.OPT_FLAG
# XLA's older CPU code generators (elemental IR emitters) instead of its MLIR fusion emitters: measured
# 2026-12-22 on the 2-core machine, jax 0.10.2, each alone: tests/core/test_trainer.py 47 s -> 36 s (33 s ->
# 23 s of XLA compiling), CPIG's learning test + the golden-metrics runs 162 s -> 129 s, two MJX-vs-C
# dynamics tests 82 s -> 63 s; the golden metrics stay within their tolerance. XLA aborts the process on a
# flag it does not know, so a jaxlib without this one (a later version) is probed first and then skipped.
EMITTER_FLAG = "--xla_cpu_use_fusion_emitters"
# XLA:CPU's optimisation preset for runtime (`CPU_OPT_PRESET_FAST_RUNTIME`; XLA's default preset is
# `CPU_OPT_PRESET_DEFAULT`), beside the two flags above: measured 2026-12-24 on the 2-core machine, jax
# 0.10.2, `-n 0`, alternating with the default three times: HATD3's and CPIG-DM's learning tests 84.1 / 85.7
# / 84.6 s -> 79.5 / 77.4 / 75.8 s (their two chunk compiles 17.4 s -> 14.6-17.0 s), test_mamujoco_parity.py
# 124.5 -> 113.9 s (MJX step compiles 60.8 -> 55.5 s), tests/cli/test_cli.py 217 -> 181 s; the golden
# metrics, the trainer, the learner steps and the parity tests pass with it. Probed like the emitter flag
# (a jaxlib without it skips it).
PRESET_FLAG = "--xla_cpu_opt_preset"


def _xla_accepts(flag: str) -> bool:
    """Whether this jaxlib's XLA starts with `flag` in XLA_FLAGS (it aborts on unknown flags)."""
    env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode == 0


_flags = os.environ.get("XLA_FLAGS", "")
# The first process records whether the user named the level (xdist workers see the flag it adds).
os.environ.setdefault(fast_compile.LEVEL_GIVEN_VAR, "1" if OPT_FLAG in _flags else "0")
if OPT_FLAG not in _flags:
    _flags = f"{_flags} {OPT_FLAG}=1"
if EMITTER_FLAG not in _flags and _xla_accepts(f"{EMITTER_FLAG}=false"):
    _flags = f"{_flags} {EMITTER_FLAG}=false"  # xdist workers inherit it: only the controller probes
if PRESET_FLAG not in _flags and _xla_accepts(f"{PRESET_FLAG}=CPU_OPT_PRESET_FAST_RUNTIME"):
    _flags = f"{_flags} {PRESET_FLAG}=CPU_OPT_PRESET_FAST_RUNTIME"
os.environ["XLA_FLAGS"] = _flags.strip()
# Child processes of the modules marked `children_compile_fast` (the CLI, the MuJoCo CLI run, the render
# CLI, the reproduction driver, the device runner, the benchmark smoke, the sharding child, the multihost
# workers) run at LLVM level 0 (tests/fast_compile.py): they train a few hundred steps each, so their time is
# XLA compiling. Their numbers are compared with other children's of the same flags, recomputed in this
# process from what they saved (playback from a checkpoint), or with a tolerance (the multihost workers'
# against this process's run, rtol 1e-4); the persistent cache keys on XLA_FLAGS, so they share compiles with
# each other, not with this process. This process and unmarked modules' children keep level 1.
CHILD_XLA_FLAGS = fast_compile.child_xla_flags(os.environ["XLA_FLAGS"])

TOP_MODULES = 15  # rows of the per-module time table printed at the end
TOP_PROGRAMS = 10  # rows of the per-program compile table printed at the end
KEEP_VAR = "CPIG_TEST_JAX_CACHE_DIR"
CACHE_ENV = {
    # Cache every program, however quick to compile: the tiny test configs compile in well under the
    # default 1 s threshold, but one test file compiles hundreds of them.
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
}
SLOW_COMPILE_S = 0.5  # compiles shorter than this (mostly cache loads) stay out of the program table
_CACHE_DIR = pytest.StashKey[str]()
_WORKER_STATS = pytest.StashKey[list]()
_stats = {"hits": 0, "misses": 0, "compile_s": 0.0}
_compile_by_module: dict[str, float] = {}  # XLA seconds per test module (fixtures included), this process
# XLA seconds and compiles per jitted program name (`jit(train_chunk)`, ...) and test module, this process:
# which program to share or shrink. Persistent-cache loads count too, at their (small) load time.
_compile_by_program: dict[str, dict[str, list]] = {}
_wall_by_module: dict[str, float] = {}  # setup + call + teardown seconds per test module (the controller's)
_current_module = ["(collection)"]
_owned_dir: str | None = None


def _count_event(event: str, **_: object) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _stats["hits"] += 1
    elif event == "/jax/compilation_cache/cache_misses":
        _stats["misses"] += 1


def _count_duration(event: str, duration_secs: float, fun_name: str = "?", **_: object) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _stats["compile_s"] += duration_secs
        module = _current_module[0]
        _compile_by_module[module] = _compile_by_module.get(module, 0.0) + duration_secs
        if duration_secs >= SLOW_COMPILE_S:
            entry = _compile_by_program.setdefault(str(fun_name), {}).setdefault(module, [0, 0.0])
            entry[0] += 1
            entry[1] += duration_secs


def _use_cache(cache_dir: str) -> None:
    """Point this process (jax.config: JAX may have read the environment already) and its children
    (environment variables) at `cache_dir`."""
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache_dir
    os.environ.update(CACHE_ENV)
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.monitoring.register_event_listener(_count_event)
    jax.monitoring.register_event_duration_secs_listener(_count_duration)


def pytest_configure(config: pytest.Config) -> None:
    global _owned_dir
    config.addinivalue_line("markers", "xdist_group(name): run these tests on one pytest-xdist worker")
    config.addinivalue_line(
        "markers", "children_compile_fast: this module's child processes run XLA at LLVM level 0 (conftest)"
    )
    config.addinivalue_line(
        "markers", "compile_fast: this module's programs compile with most XLA optimisations off (conftest)"
    )
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None:  # an xdist worker: use the controller's directory
        cache_dir = workerinput["jax_cache_dir"]
    elif os.environ.get(KEEP_VAR):
        cache_dir = os.environ[KEEP_VAR]
        os.makedirs(cache_dir, exist_ok=True)
    else:
        cache_dir = _owned_dir = tempfile.mkdtemp(prefix="cpig_jax_test_cache_")
    config.stash[_CACHE_DIR] = cache_dir
    _use_cache(cache_dir)


# --- pytest-xdist (`make test`: -n 2 --dist loadgroup --no-loadscope-reorder) ---
# Each module runs whole on one worker, so that its module fixtures and functools-cached jitted functions
# are built once; test_learning_baselines.py's six independent ~50 s tests are spread instead. The heavy
# modules are handed out first, heaviest first (seconds on the 2-core machine, serial, 2026-12-13), so the
# two workers end together instead of one finishing a long test alone.
SPREAD = {"test_learning_baselines.py"}
HEAVY_FIRST = [
    "test_mamujoco_parity.py",  # ~190 s, MJX compiles
    "test_bench.py",  # ~130 s, subprocesses
    "test_mamujoco_env.py",  # ~130 s, MJX compiles
    "test_learning.py",  # ~120 s
    "test_cpig_mechanisms.py",  # ~100-150 s, three learners trained on fixed batches
    "test_cli.py",  # ~110 s, subprocesses
    "test_multihost.py",  # ~100 s, 2 worker processes + the reference
    "test_reproduce.py",  # ~200 s (loaded machine): two cells side by side as subprocesses, stopped, resumed
    "test_run_mujoco.py",  # ~95 s, subprocess
    "test_trainer.py",  # ~75 s
    "test_learning_baselines.py",  # 6 tests of 25-75 s
    "test_sharding.py",  # ~50 s, subprocess
]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if getattr(config, "workerinput", None) is None:
        return  # not an xdist worker: pytest's own order
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    for item in items:  # a module not listed but with slow tests: right after the listed ones
        if item.get_closest_marker("slow") is not None:
            rank.setdefault(item.path.name, len(HEAVY_FIRST))
    for item in items:
        if item.path.name not in SPREAD:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    items.sort(key=lambda item: rank.get(item.path.name, len(HEAVY_FIRST) + 1))  # stable: else file order


@pytest.fixture(scope="module", autouse=True)
def _children_compile_fast(request: pytest.FixtureRequest):
    """In a module marked `children_compile_fast`, its children get CHILD_XLA_FLAGS (they inherit
    os.environ); this process's XLA backend is started first, so it keeps the level it started with."""
    if request.node.get_closest_marker("children_compile_fast") is None:
        yield
        return
    jax.devices()  # the backend reads XLA_FLAGS once, at its start
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("XLA_FLAGS", CHILD_XLA_FLAGS)
        yield


@pytest.fixture(scope="module", autouse=True)
def _compile_fast(request: pytest.FixtureRequest):
    """In a module marked `compile_fast`, the programs this process compiles, its module fixtures' included
    (autouse fixtures start first within their scope), get most XLA optimisations off
    (tests/fast_compile.py: `optimisations_off`)."""
    if request.node.get_closest_marker("compile_fast") is None:
        yield
        return
    with fast_compile.optimisations_off():
        yield


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node) -> None:
    """xdist controller: hand each worker the session's cache directory."""
    node.workerinput["jax_cache_dir"] = node.config.stash[_CACHE_DIR]


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error) -> None:
    stats = getattr(node, "workeroutput", {}).get("jax_cache_stats")
    if stats:
        node.config.stash.setdefault(_WORKER_STATS, []).append(stats)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem):
    _current_module[0] = item.path.relative_to(item.config.rootpath).as_posix()
    return (yield)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    module = report.nodeid.split("::")[0]
    _wall_by_module[module] = _wall_by_module.get(module, 0.0) + report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:
        workeroutput["jax_cache_stats"] = {
            **_stats,
            "by_module": dict(_compile_by_module),
            "by_program": _compile_by_program,
        }


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    stats = [dict(_stats), *config.stash.get(_WORKER_STATS, [])]
    hits, misses = (sum(s[k] for s in stats) for k in ("hits", "misses"))
    compile_s = sum(s["compile_s"] for s in stats)
    if hits + misses == 0:
        return  # nothing compiled (--collect-only, pure-Python tests)
    terminalreporter.write_line(
        f"JAX persistent compilation cache (this process and xdist workers, not subprocesses): "
        f"{hits} hits, {misses} misses; {compile_s:.0f} s compiling in XLA"
    )
    # Where the suite's time goes, per test module: what to cut first when the suite is too slow.
    compile_by = dict(_compile_by_module)
    for s in stats[1:]:
        for module, seconds in s.get("by_module", {}).items():
            compile_by[module] = compile_by.get(module, 0.0) + seconds
    top = sorted(_wall_by_module.items(), key=lambda kv: -kv[1])[:TOP_MODULES]
    if top and (len(_wall_by_module) > 1 or len(stats) > 1):
        terminalreporter.write_line("slowest test modules (wall s, of it XLA compiling in-process s):")
        for module, wall in top:
            terminalreporter.write_line(f"  {wall:7.1f} {compile_by.get(module, 0.0):7.1f}  {module}")
    by_program = [_compile_by_program, *(s.get("by_program", {}) for s in stats[1:])]
    write_program_table(terminalreporter, by_program)


def write_program_table(terminalreporter, tables: list[dict[str, dict[str, list]]]) -> None:
    """The jitted programs that took the most XLA seconds over all processes' tables (name -> module ->
    [compiles, seconds]), each with its compile count and the modules that compiled it most."""
    merged: dict[str, dict[str, list]] = {}
    for table in tables:
        for name, modules in table.items():
            for module, (count, seconds) in modules.items():
                entry = merged.setdefault(name, {}).setdefault(module, [0, 0.0])
                entry[0] += count
                entry[1] += seconds

    def total(modules: dict[str, list]) -> float:
        return sum(seconds for _, seconds in modules.values())

    top = sorted(merged.items(), key=lambda kv: -total(kv[1]))[:TOP_PROGRAMS]
    if not top:
        return
    terminalreporter.write_line(
        f"programs that took the most XLA compiling (s, compiles of at least {SLOW_COMPILE_S} s, program, "
        "the modules that compiled it most):"
    )
    for name, modules in top:
        count = sum(c for c, _ in modules.values())
        most = sorted(modules.items(), key=lambda kv: -kv[1][1])[:3]
        where = ", ".join(f"{Path(m).name} {c}x {s:.0f} s" for m, (c, s) in most)
        terminalreporter.write_line(f"  {total(modules):7.1f} {count:4d}  {name}: {where}")


def pytest_unconfigure(config: pytest.Config) -> None:
    if _owned_dir is not None and getattr(config, "workerinput", None) is None:
        shutil.rmtree(_owned_dir, ignore_errors=True)
