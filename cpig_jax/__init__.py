"""cpig_jax: CPIG and its baselines for cooperative multi-agent RL, every training step one jitted program.

The folders, lowest layer first (`tests/test_imports.py` checks that nothing imports from a later one):
- `nets/` network building blocks (MLPs, initialisers, twin critics); `rl/` RL pieces shared by several
  algorithms (TD targets, PPO's advantages and clipped losses, the stochasticity metric);
- `core/` the trainer (acting, environment steps, replay, evaluation in one `lax.scan`), its settings and
  `Config`, the replay buffer, the optimiser, the batch types, the device mesh; `algos/` the algorithms
  behind one interface and their registry (`algos/cpig/`, `algos/harl/`, `algos/cmaven/`, `algos/cmae/`,
  `algos/mappo.py`, `algos/mat.py`);
- `runs/` a run's folder (its spec, outputs, checkpoints, TensorBoard events, progress line, playback);
- `viz/` rendering episodes and the HTML report; `cli/` the training command (`python -m cpig_jax.run`).
The environments are the top-level package `envs`.
"""
