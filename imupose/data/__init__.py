"""Motion banks on disk, splits and subsets, batches, and the training/evaluation input pipeline."""
