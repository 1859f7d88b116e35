"""Benchmarks of granular, by subject: md, gqsm, asd, prepare, ensembles, geometry,
memory and the reliability catalogue (benchmarks/README.md lists them).

Each benchmark is a module run from the repository root with ``python -m``, for example
``python -m benchmarks.gqsm.events --sizes 256``; it prints a table and writes JSON to
``benchmarks/results/`` (:func:`benchmarks.common.results_dir`). Every ``main(argv)``
also runs in-process: tests/test_benchmarks.py runs each one at a tiny size.
"""
