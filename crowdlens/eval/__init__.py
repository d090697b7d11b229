"""Evaluation: switching controllers, batched runs, metric tables."""
