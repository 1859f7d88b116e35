"""ASD benchmarks: the parametric simplex against HiGHS from scratch."""
