"""Benchmarks of dualdiff3d-ns: the sparse-view harness and its report (also runnable as files from a checkout)."""
