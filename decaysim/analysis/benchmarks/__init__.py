"""Benchmarks against the thesis timings (DESIGN section 5); each returns a dict of numbers."""
