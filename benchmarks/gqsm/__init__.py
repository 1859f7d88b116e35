"""GQSM benchmarks: events, moves and their stages, linear algebra, ties, archive checks."""
