"""Geometry benchmarks: the pair searches."""
