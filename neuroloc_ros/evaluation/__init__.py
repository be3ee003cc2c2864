"""Evaluation: metrics, the report every evaluator writes, reference baselines, `neuroloc eval`."""
