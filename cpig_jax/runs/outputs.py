"""The run directory's files: config.json, metrics.csv, summary.json and curve.png.

metrics.csv is the source of truth for the curves: one row per evaluation per run (sweep point x seed),
appended and flushed after every chunk; summary.json and curve.png are recomputed from its rows.
Floats are written with `repr`, so a value read back is bit-identical to the float32 it came from.

A write that fails (disk full, no permission, I/O error) raises `WriteError`, one line naming the file,
what was being written, about how many bytes it needs and how many are free there; it leaves no partial
file behind (an atomic write removes its temporary, an append is cut back to the rows before it).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import shutil
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

FIRST_COLUMNS = ("step", "seed")
AFTER_SWEEP_COLUMNS = ("wall_time", "eval_return", "eval_return_std")
_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "numpy")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


class WriteError(Exception):
    """An output or checkpoint could not be written (disk full, permissions, I/O error)."""


def free_bytes(path: Path) -> int | None:
    """Bytes free for this user on the filesystem that holds `path` (or its nearest existing parent)."""
    path = Path(path).absolute()
    for candidate in (path, *path.parents):
        if candidate.exists():
            try:
                return shutil.disk_usage(candidate).free
            except OSError:
                return None
    return None


def os_reason(err: BaseException) -> str:
    """The one-line cause of a failed write: the OS's words for an OSError, else the error's own text."""
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    return " ".join(str(err).split())[:200] or type(err).__name__


def write_error(path: Path, what: str, err: BaseException, need: int | None) -> WriteError:
    """The WriteError for `err` while writing `what` to `path`, with the space it needs and the space free."""
    free = free_bytes(path)
    space = []
    if need is not None:
        space.append(f"needs about {human_bytes(need)}")
    space.append(f"{human_bytes(free)} free there" if free is not None else "free space unknown")
    return WriteError(f"cannot write {what} to {path}: {os_reason(err)} ({', '.join(space)})")


def write_text_atomic(path: Path, text: str, what: str | None = None) -> None:
    """Write then rename, so a reader (or a crash) never sees half a file; WriteError when it fails."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise write_error(path, what or path.name, err, len(text.encode())) from None


def write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def columns(sweep_keys: tuple[str, ...], metric_names: list[str]) -> list[str]:
    """step, seed, the swept keys, wall_time, eval_return, eval_return_std, then the other metrics sorted."""
    fixed = set(FIRST_COLUMNS) | set(sweep_keys) | set(AFTER_SWEEP_COLUMNS) | {"env_steps"}
    rest = sorted(set(metric_names) - fixed)
    return [*FIRST_COLUMNS, *sweep_keys, *AFTER_SWEEP_COLUMNS, *rest]


def chunk_rows(
    metrics: dict[str, np.ndarray], runs: list[tuple[dict[str, float], int]], wall_time: float
) -> list[dict[str, Any]]:
    """One row per run from a chunk's metrics (arrays with a leading [n_runs] axis)."""
    values = {  # each metric converted once: float32 ones to their shortest digits
        k: [short_float(x) for x in v] if np.asarray(v).dtype == np.float32 else [float(x) for x in v]
        for k, v in metrics.items()
        if k != "env_steps"
    }
    rows = []
    for i, (point, seed) in enumerate(runs):
        row: dict[str, Any] = {
            "step": int(metrics["env_steps"][i]),
            "seed": seed,
            **point,
            "wall_time": wall_time,
        }
        row.update({k: v[i] for k, v in values.items()})
        rows.append(row)
    return rows


def _format(value: Any) -> str:
    if isinstance(value, bool | int | np.integer):
        return str(int(value))
    return repr(float(value))


def short_float(value: Any) -> float:
    """A float32 metric as the float64 of float32's shortest round-trip digits (`np.float32(x)` gives the
    same bits back): metrics.csv then writes it in about half the characters of the float32 value's exact
    float64 repr, and the rows read back equal the rows written."""
    return float(str(np.float32(value)))


def format_rows(rows: list[dict[str, Any]], header: list[str], with_header: bool) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    if with_header:
        writer.writerow(header)
    for row in rows:
        writer.writerow([_format(row[c]) for c in header])
    return buf.getvalue()


class MetricsCSV:
    """metrics.csv, appended after every chunk and fsynced so rows are on disk before the checkpoint is."""

    def __init__(self, path: Path, header: list[str]):
        self.path, self.header = path, header

    def append(self, rows: list[dict[str, Any]]) -> None:
        """Append `rows`, fsynced; on a failed write the file is cut back to what it was (WriteError)."""
        before = self.path.stat().st_size if self.path.exists() else 0
        text = format_rows(rows, self.header, with_header=before == 0)
        try:
            with open(self.path, "a") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            try:
                os.truncate(self.path, before)  # no half row: the file ends where the last whole append did
            except OSError:
                pass  # read_rows drops a last line without its newline anyway
            steps = sorted({int(r["step"]) for r in rows})
            what = f"{self.path.name} (the rows of env step {', '.join(map(str, steps))})"
            raise write_error(self.path, what, err, len(text.encode())) from None

    def rewrite(self, rows: list[dict[str, Any]]) -> None:
        write_text_atomic(self.path, format_rows(rows, self.header, with_header=True))


def read_rows(path: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """Header and rows of a metrics.csv, numbers parsed (step and seed as int, the rest as float).

    A last line without its newline (a write cut short by a crash) is dropped: it is after the latest
    checkpoint, since rows are written before the checkpoint that covers them.
    """
    text = path.read_text()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, [])
    rows = [
        {c: (int(v) if c in FIRST_COLUMNS else float(v)) for c, v in zip(header, values, strict=True)}
        for values in reader
        if values
    ]
    return header, rows


def group_by_point(
    rows: list[dict[str, Any]], sweep_keys: tuple[str, ...]
) -> dict[tuple, list[dict[str, Any]]]:
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in sweep_keys), []).append(row)
    return groups


def reached_by_every_seed(rows: list[dict[str, Any]], sweep_keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """The rows up to the last step that every seed of their sweep point reached.

    The seeds of one run step in lockstep, so this keeps every row of it; a cell merged from seed parts
    (experiments/reproduce.py) can hold a part stopped short, and a curve or final value past that step would
    be a mean over fewer seeds than its label says. The rows past it stay in metrics.csv.
    """
    keep = []
    for group in group_by_point(rows, sweep_keys).values():
        common = min(last_step_by_seed(group).values())
        keep += [r for r in group if r["step"] <= common]
    return keep if len(keep) < len(rows) else rows


def last_step_by_seed(rows: list[dict[str, Any]]) -> dict[int, int]:
    """seed -> the last step it has a row at (one sweep point's rows)."""
    last: dict[int, int] = {}
    for r in rows:
        last[r["seed"]] = max(last.get(r["seed"], r["step"]), r["step"])
    return last


def eval_curve(rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean over seeds, std over seeds) of eval_return for one sweep point."""
    steps = np.array(sorted({r["step"] for r in rows}))
    by_step: dict[int, list[float]] = {}
    for r in rows:
        by_step.setdefault(r["step"], []).append(r["eval_return"])
    means = np.array([np.mean(by_step[s]) for s in steps])
    stds = np.array([np.std(by_step[s]) for s in steps])
    return steps, means, stds


def point_label(sweep_keys: tuple[str, ...], point: tuple) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in zip(sweep_keys, point, strict=True))


def summarize(rows: list[dict[str, Any]], sweep_keys: tuple[str, ...]) -> dict[str, Any]:
    """Final eval return mean/std over seeds per sweep point (at the last step all its seeds reached), and the
    best (point, step) mean."""
    points, best = [], None
    for point, group in group_by_point(reached_by_every_seed(rows, sweep_keys), sweep_keys).items():
        steps, means, stds = eval_curve(group)
        finite = np.where(np.isfinite(means), means, -np.inf)
        top = int(np.argmax(finite))
        entry = {
            **dict(zip(sweep_keys, point, strict=True)),
            "seeds": sorted({r["seed"] for r in group}),
            "final_step": int(steps[-1]),
            "final_eval_return_mean": _json_float(means[-1]),
            "final_eval_return_std": _json_float(stds[-1]),
            "best_eval_return_mean": _json_float(means[top]),
            "best_step": int(steps[top]),
        }
        points.append(entry)
        if best is None or finite[top] > best[0]:
            best = (
                finite[top],
                {
                    **dict(zip(sweep_keys, point, strict=True)),
                    "step": int(steps[top]),
                    "eval_return_mean": entry["best_eval_return_mean"],
                },
            )
    return {"sweep_keys": list(sweep_keys), "points": points, "best": best[1] if best else None}


def _json_float(x: float) -> float | None:
    """JSON has no NaN: a diverged run reports null."""
    return float(x) if math.isfinite(x) else None


def plot_curve(rows: list[dict[str, Any]], sweep_keys: tuple[str, ...], path: Path, title: str) -> None:
    """Eval return vs env steps: mean over seeds, +- std band, one line per sweep point (up to the last step
    all its seeds reached)."""
    import matplotlib

    matplotlib.use("Agg")  # no display on servers; also keeps plotting out of any GUI event loop
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for point, group in group_by_point(reached_by_every_seed(rows, sweep_keys), sweep_keys).items():
        steps, means, stds = eval_curve(group)
        n_seeds = len({r["seed"] for r in group})
        over = f"mean +- std over {n_seeds} seeds" if n_seeds != 1 else "1 seed"
        label = ", ".join(filter(None, [point_label(sweep_keys, point), over]))
        (line,) = ax.plot(steps, means, label=label)
        ax.fill_between(steps, means - stds, means + stds, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("eval return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise write_error(path, path.name, err, None) from None
    finally:
        plt.close(fig)
