"""TensorBoard event files of a run (`python -m cpig_jax.run --tensorboard`), written from the host.

metrics.csv stays the source of truth; this is a second view of the same rows. After every chunk each
row (one per (sweep point, seed) run) is written as scalars, one per metric, at its env step, into
`<run dir>/tensorboard/<run name>/`, where the run name is the seed and the sweep point
(`seed=0`, `seed=1,actor_lr=0.001`): `tensorboard --logdir <run dir>/tensorboard` shows one curve per run.
Non-finite values (train_* of a chunk in which no training episode ended) are left out. A resumed run
purges the events after its checkpoint's step, so the steps it replays are not drawn twice.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

DIRNAME = "tensorboard"
KEY_COLUMNS = ("step", "seed")


def run_name(seed: int, point: dict[str, float]) -> str:
    """The TensorBoard run (sub-directory) name of one run: `seed=S` then the swept values."""
    return ",".join([f"seed={seed}", *(f"{k}={v:g}" for k, v in point.items())])


class TensorBoardLog:
    """One tensorboardX SummaryWriter per run; `write(rows)` after each chunk, `close()` at the end."""

    def __init__(
        self, run_dir: Path, runs: list[tuple[dict[str, float], int]], purge_step: int | None = None
    ):
        from tensorboardX import SummaryWriter

        self.sweep_keys = tuple(runs[0][0]) if runs else ()
        self.writers = {
            (seed, tuple(point.values())): SummaryWriter(
                str(run_dir / DIRNAME / run_name(seed, point)),
                purge_step=purge_step,
                flush_secs=3600,  # flushed explicitly after each chunk
            )
            for point, seed in runs
        }

    def write(self, rows: list[dict[str, Any]]) -> None:
        skip = set(KEY_COLUMNS) | set(self.sweep_keys)
        for row in rows:
            writer = self.writers[(row["seed"], tuple(row[k] for k in self.sweep_keys))]
            for name, value in row.items():
                if name not in skip and math.isfinite(float(value)):
                    writer.add_scalar(name, float(value), global_step=int(row["step"]))
            writer.flush()

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()
