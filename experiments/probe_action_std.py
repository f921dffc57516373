"""Does any of CPIG's own reference-loss readings make its consistency policy depend on the noise z?

CPIG's one-step consistency policy ignores z on sparse tasks from the first learning chunk on
(`action_std_z` <= 0.005, experiments/results/diagnostics/README.md), while no reward has been seen and B+
is empty, so only the Q term trains it. This probe asks whether a reference loss that acts before any
reward would keep z in play: CPIG is trained from a fresh learner on ONE fixed replay batch of uniformly
random actions (the toy env of the tests, `tests.algos.cpig.test_action_std.toy_batch`; action std about
0.2) and
`action_std_z` is read after 1 and after N updates, for

- the defaults (B+ needs R >= Q + 0.1 and R above the batch mean: empty before any reward),
- the paper's B+ rule (margin 0, no baseline: about half of a reward-free batch enters),
- eq. 12's consistency form instead of the reconstruction form,
- both, and both with eta = 0 (the reference loss alone: behaviour cloning of the random actions).

Usage: JAX_PLATFORMS=cpu python experiments/probe_action_std.py [--updates 300]
(imports the tests' toy batch, so run it from the repository root).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cpig_jax.algos.cpig.learner import make_cpig  # noqa: E402
from cpig_jax.core.config import Config, make_hparams  # noqa: E402
from tests.algos.cpig.test_action_std import NETS, toy_batch, updates_metrics  # noqa: E402

PAPER_BPLUS = dict(reference_margin=0.0, reference_baseline=False)
READINGS = {
    "defaults": {},
    "paper's B+ rule": PAPER_BPLUS,
    "consistency form": dict(ref_loss="consistency"),
    "paper's B+ rule + consistency form": dict(PAPER_BPLUS, ref_loss="consistency"),
    "the same, eta = 0 (reference loss alone)": dict(PAPER_BPLUS, ref_loss="consistency", eta=0.0),
}


def std_z(algo, hp, batch, n: int) -> float:
    return float(updates_metrics(algo, hp, batch, n=n)["action_std_z"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=300, help="updates before the second reading")
    args = p.parse_args(argv)
    env, batch = toy_batch(256)
    print(f"replay batch: action std {float(jnp.std(batch.actions)):.3f} (uniform random actions x 0.4)")
    print(f"\n| reading | action_std_z after 1 update | after {args.updates} |\n|---|---:|---:|")
    for name, extra in READINGS.items():
        config = Config(algo="cpig", **{**NETS, "n_boundaries": 20}, **extra)
        algo, hp = make_cpig(config, env), make_hparams(config)
        first, last = (std_z(algo, hp, batch, n) for n in (1, args.updates))
        print(f"| {name} | {first:.4f} | {last:.4f} |", flush=True)
    print(f"\njax {jax.__version__}, {jax.devices()[0].platform}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
