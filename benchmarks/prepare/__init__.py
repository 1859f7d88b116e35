"""Preparation benchmarks: the wall time of prepare by stage."""
