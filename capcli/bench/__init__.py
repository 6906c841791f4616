"""Benchmark commands (not timed tests): measure, print, compare ratios within one run."""
