"""Loss, train state, the jitted train step, the loop, data parallelism and checkpoints."""
