"""Return scales: which number an episode return is, team mean or sum over agents.

Every env here returns one team reward per step, the MEAN of the agents' rewards (MPE: mpe2's per-agent
rewards averaged; MaMuJoCo: one shared reward). HARL, whose settings and loggers the paper's baselines and
numbers come from, reports MPE returns as the SUM over agents (its PettingZoo MPE wrapper gives every agent
the sum of the agents' rewards) and MaMuJoCo returns as the one shared reward. So:

- "team_mean": this project's team reward, as trained on and as metrics.csv's `eval_return` holds it;
- "agent_sum": the sum over agents, n_agents x team mean;
- "paper": the paper's (HARL's) scale: "agent_sum" on MPE, "team_mean" on MaMuJoCo.
"""

from __future__ import annotations

RETURN_SCALES = ("team_mean", "agent_sum", "paper")
AGENT_SUM_ENVS = ("navigation", "reference")  # HARL sums these envs' rewards over agents (its MPE wrapper)


def check_scale(scale: str) -> str:
    if scale not in RETURN_SCALES:
        raise ValueError(f"return scale {scale!r}: must be one of {', '.join(RETURN_SCALES)}")
    return scale


def return_factor(env: str, n_agents: int, scale: str) -> float:
    """What a team-mean return is multiplied by to read on `scale`."""
    check_scale(scale)
    if scale == "agent_sum" or (scale == "paper" and env in AGENT_SUM_ENVS):
        return float(n_agents)
    return 1.0


RETURN_COLUMNS = ("eval_return", "eval_return_std")  # the metrics.csv columns a return scale applies to


def scale_rows(rows: list[dict], factor: float) -> list[dict]:
    """metrics.csv rows with their evaluation returns multiplied by `factor` (`return_factor`)."""
    if factor == 1.0:
        return rows
    return [{**r, **{k: r[k] * factor for k in RETURN_COLUMNS if k in r}} for r in rows]


def scale_label(env: str, scale: str) -> str:
    """How a table names the scale of `env`'s returns on `scale`."""
    summed = return_factor(env, 2, scale) != 1.0
    return "sum over agents" if summed else "team mean"
