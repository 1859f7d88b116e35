"""The ``granular`` command line: ``granular prepare`` and ``granular info``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from granular.errors import GranularError


def _cmd_prepare(args: argparse.Namespace) -> int:
    from granular.prepare import prepare
    from granular.statics import isostaticity

    t0 = time.perf_counter()
    packing = prepare(args.n, seed=args.seed, p=args.p, progress=not args.quiet, arch=args.arch)
    elapsed = time.perf_counter() - t0
    packing.metadata["wall_time_s"] = round(elapsed, 3)
    path = packing.save(args.output)
    print(isostaticity(packing, args.p))
    print(f"saved {path} ({packing.n} discs, {elapsed:.1f} s)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from granular.packing import Packing
    from granular.statics import isostaticity

    packing = Packing.load(args.path)
    meta = packing.metadata
    print(f"{args.path}: {packing!r}")
    for key in ("generator", "n", "seed", "p", "attempt"):
        if key in meta:
            print(f"  {key}: {meta[key]}")
    print(isostaticity(packing, float(meta.get("p", 1.0))))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    parser = argparse.ArgumentParser(prog="granular", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("prepare", help="prepare an isostatic sample by isotropic compaction")
    p.add_argument("--n", type=int, default=1024, help="number of discs (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--p", type=float, default=1.0, help="confining pressure (default 1)")
    p.add_argument("-o", "--output", required=True, help="HDF5 file to write")
    p.add_argument("--arch", default=None, help="Taichi arch: cpu (default), gpu, cuda, ...")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_prepare)

    i = sub.add_parser("info", help="describe a sample file and check its isostaticity")
    i.add_argument("path", help="HDF5 sample written by `granular prepare`")
    i.set_defaults(func=_cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``granular`` script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except GranularError as exc:
        print(f"granular: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
