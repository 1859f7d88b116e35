"""What an ndarray argument adds to a Taichi kernel launch: the cost behind the MD
engine's choice of fields of a size class over kernels taking their arrays as arguments
(docs/performance.md, "The test suite").

Three kernels that add 1 to one element: on a field (the MD kernels' form), with one
ndarray argument and with eight; each launched ``--launches`` times after a first
(compiling) call, in ``--repeats`` rounds, the fastest round counting. Prints the
microseconds per launch and the cost per ndarray argument, and writes
``md_launch_args.json`` in the results folder.

Usage::

    .venv/bin/python -m benchmarks.md.launch_args
"""


import argparse
import time

import taichi as ti

from benchmarks.common import command, machine, result_path, write_json
from granular.kernels import ensure_init

_ARR = ti.types.ndarray(dtype=ti.f64, ndim=1)
_field: dict = {}


@ti.kernel
def _on_field(f: ti.template()):
    f[0] += 1.0


@ti.kernel
def _one(a0: _ARR):
    a0[0] += 1.0


@ti.kernel
def _eight(a0: _ARR, a1: _ARR, a2: _ARR, a3: _ARR, a4: _ARR, a5: _ARR, a6: _ARR,
           a7: _ARR):
    a0[0] += 1.0


def per_launch(call, launches: int, repeats: int) -> float:
    """Fastest mean seconds per ``call()`` over ``repeats`` rounds of ``launches``."""
    call()   # compiles
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(launches):
            call()
        best = min(best, (time.perf_counter() - t0) / launches)
    return best


def main(argv: "list[str] | None" = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--launches", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    ensure_init()
    field = ti.field(ti.f64, shape=8)
    arrays = [ti.ndarray(ti.f64, shape=8) for _ in range(8)]
    cases = {"field": lambda: _on_field(field), "1 ndarray": lambda: _one(arrays[0]),
             "8 ndarrays": lambda: _eight(*arrays)}
    us = {name: 1e6 * per_launch(call, args.launches, args.repeats)
          for name, call in cases.items()}
    per_arg = (us["8 ndarrays"] - us["1 ndarray"]) / 7
    print(f"{'kernel':<12} {'us per launch':>14}")
    for name, value in us.items():
        print(f"{name:<12} {value:>14.1f}")
    print(f"each ndarray argument adds {per_arg:.1f} us to a launch")
    out = {"command": command("benchmarks.md.launch_args", argv), "machine": machine(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "us_per_launch": us,
           "us_per_ndarray_argument": per_arg}
    print(f"wrote {write_json(result_path('md_launch_args.json'), out)}")
    return out


if __name__ == "__main__":
    main()
