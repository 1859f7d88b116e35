"""MD benchmarks: throughput against numpy and LAMMPS, the MD driver, cost against accuracy."""
