"""One learning test's run (tests/algos/test_learning_baselines.py: dense Navigation, its small networks and
budget) for several seeds and sweep points at once, vmapped, with the learner's metrics per chunk.

A static override (networks, batch, updates per step, any algorithm setting) is one compile; the traced
points (seed, and the algorithm's sweepable keys: lr, tau, gamma, exploration noise, ...) share it.

Usage (the CMAVEN diagnosis of docs/algorithms.md, "CMAVEN on dense Navigation"):
  python experiments/sweep_learning_test.py cmaven --points '[{}, {"seed": 1}, {"tau": 0.01}]'
  python experiments/sweep_learning_test.py cmaven --set '{"cmaven_mi_weight": 0.0}' --points '[{}]'
Prints one line per chunk (evaluation return per point and the named metrics), then the final value of
each point: the mean of the last four evaluations, as the test computes it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: import this checkout's packages
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402
from cpig_jax.core.config import Config, ConfigError, make_hparams, validate  # noqa: E402
from tests.algos.test_learning_baselines import LAST, MARGIN, SETTINGS  # noqa: E402
from tests.learning_utils import random_policy_return, train_points  # noqa: E402

HPARAM_KEYS = ("gamma", "actor_lr", "critic_lr")  # SETTINGS entries the tests pass as traced values


def run(algo: str, overrides: dict, points: list[dict], metrics: list[str]) -> np.ndarray:
    """Evaluation returns [chunks, points]; prints the per-chunk table as it goes."""
    settings = {**SETTINGS[algo], **overrides}
    base = {k: settings.pop(k) for k in HPARAM_KEYS if k in settings}
    config = validate(Config(algo=algo, **settings, **base))
    seeds = [int(p.get("seed", 0)) for p in points]
    traced = [{k: v for k, v in p.items() if k != "seed"} for p in points]
    hparams = [make_hparams(config, **{**base, **t}) for t in traced]
    start = time.time()

    def show(chunk: int, m: dict) -> None:
        extra = " ".join(f"{k} {np.round(np.asarray(m[k]), 3).tolist()}" for k in metrics if k in m)
        evals = np.round(np.asarray(m["eval_return"]), 2).tolist()
        print(f"chunk {chunk:2d} {time.time() - start:5.0f} s eval {evals} {extra}", flush=True)

    return train_points(config, seeds, hparams, show)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=sorted(SETTINGS))
    p.add_argument("--set", default="{}", help="JSON object of static overrides (one compile)")
    p.add_argument("--points", default="[{}]", help='JSON list of traced points, e.g. [{"seed": 1}]')
    p.add_argument("--metrics", default="", help="comma list of learner metrics to print per chunk")
    args = p.parse_args(argv)
    try:
        overrides, points = json.loads(args.set), json.loads(args.points)
    except json.JSONDecodeError as err:
        raise SystemExit(f"--set / --points: not JSON ({err})") from None
    if not isinstance(overrides, dict) or not isinstance(points, list) or not points:
        raise SystemExit("--set must be a JSON object and --points a non-empty JSON list of objects")
    try:
        evals = run(args.algo, overrides, points, [m for m in args.metrics.split(",") if m])
    except (ConfigError, TypeError) as err:
        raise SystemExit(f"{args.algo}: {err}") from None
    random = random_policy_return(envs.make("navigation"), episodes=256)
    print(f"random {random:.2f}; the test passes above {random + MARGIN:.2f}")
    for point, final in zip(points, evals[-LAST:].mean(axis=0), strict=True):
        print(f"{args.algo} {overrides} {point}: final {final:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
