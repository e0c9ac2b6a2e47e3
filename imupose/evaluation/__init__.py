"""Metrics, the evaluation pipeline, studies over banks and plots."""
