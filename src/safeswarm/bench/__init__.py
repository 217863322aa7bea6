"""Benchmarks, run by `safeswarm bench`; every figure is measured beside its baseline."""
