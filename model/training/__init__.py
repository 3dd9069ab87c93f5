"""Learning: datasets and windows, the two training stages, optimization, checkpoints, run
configuration and recipes, validation and the gradient-conflict analysis."""
