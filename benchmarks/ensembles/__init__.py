"""Ensemble benchmarks: cost over finished ensembles, the reproduce estimate, windows."""
