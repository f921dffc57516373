"""The training machinery every algorithm shares: settings and configuration, the jitted trainer (acting,
environment steps, replay, evaluation), the replay buffer, the optimiser and target averaging, the batch
types, and the device mesh for seeds."""
