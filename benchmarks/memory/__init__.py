"""Memory benchmarks: peak resident memory per disc."""
