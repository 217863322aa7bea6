"""Evaluation: whole episodes of any policy, metrics with confidence intervals."""
