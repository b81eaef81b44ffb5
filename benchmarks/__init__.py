"""Benchmarks: they measure speed; tests/ asserts behaviour."""
