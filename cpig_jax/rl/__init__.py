"""RL pieces shared by several algorithms: TD targets and critic losses (`td`), PPO's advantages, value
normalisation and clipped objectives (`ppo`), the behaviour-policy stochasticity metric (`stochasticity`)."""
