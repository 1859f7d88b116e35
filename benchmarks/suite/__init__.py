"""Benchmarks of the test suite itself: where its CPU time goes."""
