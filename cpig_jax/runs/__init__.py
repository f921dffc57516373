"""A run's folder on disk: outputs (metrics, summary, curve), checkpoints, TensorBoard events, the
progress line, and playback of a saved run's policy."""
