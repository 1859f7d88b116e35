"""The sparse LU of G_A in GQSM: orderings and options, and refinement across moves.

Usage: python -m benchmarks.gqsm.linear_algebra [--n 1024] [--seed 0] [--q-max 0.06]
       [--orderings-n 1024 4900] [--no-refinement] [--boundary walls|periodic]

1. Orderings: on the starting network of prepare(N, seed) for each N of
   ``--orderings-n`` (default 1024 and 4900), SuperLU with COLAMD (its default), MMD
   on A^T + A, MMD on A^T A, the natural order, COLAMD with smaller supernodes and
   panels (relax, panel_size), the natural order on the matrix permuted by the COLAMD
   column order of an earlier LU (reusing the ordering), the natural order on a
   geometric nested-dissection order of the discs (:func:`nested_dissection`),
   threshold pivoting on the reused order (``diag_pivot_thresh`` 1, 0.1, 0.01, 0), and
   KLU as GQSM calls it, afresh, with the ordering kept
   (:class:`~granular.drivers.gqsm.KeptOrdering`) and refactorised with its pivot order
   (:class:`~granular.drivers.gqsm.updates.SwapChain`): factorisation time and fill;
   then SuperLU (relax 1, panel 1) against KLU (GQSM's options: COLAMD, partial
   pivoting; and KLU's defaults) and PARDISO (pypardiso, where installed):
   factorisation, solve time with G_A and with G_A^T, and the residual of one solve.
2. Refinement across moves: during a GQSM run to q_max, after every move that swaps
   one pair, the new G_A is solved by iterative refinement preconditioned by the
   previous move's LU with a Sherman-Morrison row replacement for the swapped pair
   (:class:`granular.drivers.gqsm.RowReplaced`), to a residual of 1e-13 relative;
   iterations and time against a fresh LU, binned by the move's displacement.
``--no-refinement`` leaves part 2 out; ``--boundary periodic`` runs part 1 on
``prepare(N, seed, boundary="periodic")`` (the torus's G_A, the image shifts in its
rows). Prints both tables and writes benchmarks/results/gqsm_linear_algebra.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from benchmarks.common import loaded_gqsm, result_path, run_to, write_json
from granular.drivers.gqsm import (
    GQSMDriver,
    KeptOrdering,
    KluLU,
    RowReplaced,
    sparse_lu,
)
from granular.errors import ConvergenceError

#: SuperLU with supernodes relaxed to 1 column and panels of 1: 1.3x faster on G_A than
#: SuperLU's defaults (relax 10, panel 20), the same fill and solve time; GQSM's LU
#: before it moved to KLU.
SPLU_OPTIONS = {"relax": 1, "panel_size": 1}


def started(n: int, seed: int, boundary: str = "walls") -> GQSMDriver:
    """A GQSM driver reset on prepare(n, seed, boundary) under the biaxial path."""
    if boundary == "walls":
        return loaded_gqsm(n, seed)[2]
    from granular.loading.biaxial import Biaxial
    from granular.prepare import prepare

    packing = prepare(n, seed, boundary=boundary)
    driver = GQSMDriver()
    driver.reset(packing, Biaxial.on(packing))
    return driver


def best_of(f, k: int = 5) -> tuple[float, object]:
    """Shortest wall time of k calls of f, and its last result."""
    times, out = [], None
    for _ in range(k):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return min(times), out


def nested_dissection(driver: GQSMDriver, leaf: int = 32) -> np.ndarray:
    """A column order of G_A by geometric nested dissection of the discs.

    The discs are cut at the median of the longer side of their bounding box; the
    discs of the first half that touch the second (the separator) go last, after both
    halves, each ordered the same way down to ``leaf`` discs. A disc's two columns stay
    together; the length columns come last. Returns old column -> position, as a
    permutation for ``g[:, order]``.
    """
    dofs, n = driver.dofs, driver.n
    pos = driver.u[:-2].reshape(-1, 2)
    disc_of = np.where(dofs < 2 * n, dofs // 2, -1)
    pair = driver.aj >= 0
    adj = sp.coo_matrix((np.ones(int(pair.sum())), (driver.ai[pair], driver.aj[pair])),
                        shape=(n, n)).tocsr()
    adj = (adj + adj.T).tocsr()

    def order(discs: np.ndarray) -> list[int]:
        if len(discs) <= leaf:
            return discs.tolist()
        p = pos[discs]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        cut = p[:, axis] <= np.median(p[:, axis])
        first, second = discs[cut], discs[~cut]
        in_second = np.zeros(n, dtype=bool)
        in_second[second] = True
        touch = np.array([in_second[adj.indices[adj.indptr[d]:adj.indptr[d + 1]]].any()
                          for d in first], dtype=bool)
        return order(first[~touch]) + order(second) + first[touch].tolist()

    rank = np.empty(n, dtype=np.int64)
    ordered = order(np.unique(disc_of[disc_of >= 0]))
    rank[ordered] = np.arange(len(ordered))
    key = np.where(disc_of >= 0, 2 * rank[np.maximum(disc_of, 0)] + dofs % 2, 4 * n + dofs)
    return np.argsort(key, kind="stable")


def orderings(driver: GQSMDriver) -> list[dict]:
    """Factorisation time (ms) and fill of G_A under several column orderings."""
    g = driver.g_matrix(driver.ai, driver.aj, shift=driver.ash).tocsc()
    rows = []
    t, lu = best_of(lambda: spla.splu(g))
    rows.append({"ordering": "COLAMD (default)", "ms": 1e3 * t, "fill": lu.L.nnz + lu.U.nnz})
    for spec in ("MMD_AT_PLUS_A", "MMD_ATA", "NATURAL"):
        t, other = best_of(lambda s=spec: spla.splu(g, permc_spec=s), 3)
        rows.append({"ordering": spec, "ms": 1e3 * t, "fill": other.L.nnz + other.U.nnz})
    for relax, panel in ((1, 1), (2, 2), (5, 5)):
        t, other = best_of(lambda r=relax, p=panel: spla.splu(g, relax=r, panel_size=p))
        rows.append({"ordering": f"COLAMD, relax {relax}, panel {panel}", "ms": 1e3 * t,
                     "fill": other.L.nnz + other.U.nnz})
    # (G P)[:, c] = G[:, perm[c]] with perm = argsort(perm_c) is the order COLAMD chose
    # (the inverse, G[:, perm_c], fills 5-15 times more)
    permuted = g[:, np.argsort(lu.perm_c)].tocsc()
    t, other = best_of(lambda: spla.splu(permuted, permc_spec="NATURAL"), 3)
    rows.append({"ordering": "natural on the COLAMD order of an earlier LU", "ms": 1e3 * t,
                 "fill": other.L.nnz + other.U.nnz})
    dissected = g[:, nested_dissection(driver)].tocsc()
    t, other = best_of(lambda: spla.splu(dissected, permc_spec="NATURAL", **SPLU_OPTIONS))
    rows.append({"ordering": "natural on a geometric nested dissection", "ms": 1e3 * t,
                 "fill": other.L.nnz + other.U.nnz})
    # threshold pivoting: SuperLU takes the diagonal entry when it is at least this
    # fraction of the column's largest (1: partial pivoting)
    for threshold in (1.0, 0.1, 0.01, 0.0):
        t, other = best_of(lambda th=threshold: spla.splu(
            permuted, permc_spec="NATURAL", diag_pivot_thresh=th, **SPLU_OPTIONS), 7)
        rows.append({"ordering": f"the kept order, diag_pivot_thresh {threshold}",
                     "ms": 1e3 * t, "fill": other.L.nnz + other.U.nnz})
    t, other = best_of(lambda: KluLU(g), 7)
    rows.append({"ordering": "KLU: block triangular form and COLAMD", "ms": 1e3 * t,
                 "fill": other.nnz})
    kept, g_csr = KeptOrdering(), g.tocsr()  # the driver builds G as CSR
    kept(g_csr)  # makes the order; the timed calls reuse it, as within a GQSM event
    t, other = best_of(lambda: kept(g_csr), 7)
    rows.append({"ordering": "KLU, KeptOrdering (a fresh LU in GQSM)", "ms": 1e3 * t,
                 "fill": other.nnz})
    data = g.data.copy()  # CSC, the pattern `other` was made for
    t, _ = best_of(lambda: other.refactor(data), 7)
    rows.append({"ordering": "KLU refactorisation: same pattern and pivots (an updated "
                             "LU in GQSM)", "ms": 1e3 * t, "fill": other.nnz})
    return rows


def other_solvers(driver: GQSMDriver) -> list[dict]:
    """Factorisation and solve time (ms), with G_A and with G_A^T, and the residual
    max|G x - b| of one solve: SuperLU (relax 1, panel 1), KLU as GQSM calls it, KLU with
    its default options (AMD ordering, pivot tolerance 0.001), and PARDISO (pypardiso,
    MKL) where installed (not a dependency: ``pip install pypardiso`` to compare)."""
    g = driver.g_matrix(driver.ai, driver.aj, shift=driver.ash).tocsc()
    b = np.random.default_rng(0).standard_normal(g.shape[0])
    rows = []

    def row(name: str, factor, solve, solve_t=None) -> None:
        t_f, lu = best_of(factor, 7)
        t_s, x = best_of(lambda: solve(lu), 21)
        t_t = best_of(lambda: solve_t(lu), 21)[0] if solve_t else float("nan")
        rows.append({"solver": name, "factor_ms": 1e3 * t_f, "solve_ms": 1e3 * t_s,
                     "solve_t_ms": 1e3 * t_t, "residual": float(np.max(np.abs(g @ x - b)))})

    row("SuperLU (relax 1, panel 1)", lambda: spla.splu(g, **SPLU_OPTIONS),
        lambda lu: lu.solve(b), lambda lu: lu.solve(b, trans="T"))
    row("KLU, GQSM's options", lambda: sparse_lu(g), lambda lu: lu.solve(b),
        lambda lu: lu.solve(b, trans="T"))

    def klu_defaults():
        from nbklu import KLUSolver32Real
        klu = KLUSolver32Real()
        klu.analyze(g.shape[0], g.indptr, g.indices)
        klu.factor(g.data)
        return klu
    row("KLU, its default options", klu_defaults, lambda lu: lu.solve(b),
        lambda lu: lu.tsolve(b))
    try:
        from pypardiso import PyPardisoSolver

        def pardiso():  # analysis and factorisation from scratch, as a new G_A needs
            solver = PyPardisoSolver(mtype=11)
            solver.factorize(g.tocsr())
            return solver
        row("PARDISO (pypardiso)", pardiso, lambda lu: lu.solve(g.tocsr(), b))
    except ImportError:
        print("pypardiso not installed: PARDISO left out")
    return rows


def refinement(driver: GQSMDriver, q_max: float, dq: float = 1e-3) -> list[dict]:
    """Per swapping move: refinement iterations, its time and a fresh LU's, displacement.

    The driver's :meth:`~granular.drivers.gqsm.GQSMDriver.network_lu` is wrapped on this
    instance: each call at a configuration (A, u, unknowns) other than the previous
    call's, where the driver factorises anew, first runs the trial on the previous LU."""
    trials: list[dict] = []
    prev: dict = {}
    fresh_lu = driver.network_lu

    def network_lu():
        key = (driver.ai.tobytes(), driver.aj.tobytes(), driver.u.tobytes(),
               driver.dofs.tobytes())
        if prev and prev["key"] != key and np.array_equal(prev["dofs"], driver.dofs):
            trial = one_trial(driver, prev)
            if trial is not None:
                trials.append(trial)
        lu = fresh_lu()
        if not prev or prev["key"] != key:
            prev.update(key=key, ai=driver.ai.copy(), aj=driver.aj.copy(),
                        dofs=driver.dofs.copy(), lu=lu, u=driver.u.copy(),
                        g=driver.g_matrix(driver.ai, driver.aj).tocsr())
        return lu

    driver.network_lu = network_lu  # type: ignore[method-assign]
    run_to(driver, q_max, dq)
    return trials


def one_trial(driver: GQSMDriver, prev: dict) -> dict | None:
    """Solve the new G_A x = b by refinement on the previous LU with one row replaced."""
    old = {pair: r for r, pair in enumerate(zip(prev["ai"].tolist(), prev["aj"].tolist(),
                                                strict=True))}
    rows = [old.get(pair, -1) for pair in zip(driver.ai.tolist(), driver.aj.tolist(),
                                             strict=True)]
    new_rows = [r for r, o in enumerate(rows) if o < 0]
    freed = sorted(set(range(len(rows))) - {o for o in rows if o >= 0})
    if len(rows) != len(prev["ai"]) or len(new_rows) != 1 or len(freed) != 1:
        return None  # not a one-pair swap (a recruit or a release)
    g_new = driver.g_matrix(driver.ai, driver.aj)
    perm = np.array(rows)
    perm[new_rows[0]] = freed[0]
    try:
        m = RowReplaced(prev["lu"], freed[0], prev["g"][freed[0]].toarray().ravel(),
                        g_new[new_rows[0]].toarray().ravel())
    except ConvergenceError:
        return None
    b = np.random.default_rng(0).standard_normal(len(perm))
    x = np.zeros(len(perm))
    t0 = time.perf_counter()
    iterations = 0
    r = b.copy()
    while np.abs(r).max() >= 1e-13 * np.abs(b).max() and iterations < 30:
        rp = np.empty_like(r)
        rp[perm] = r
        x += m.solve(rp)
        iterations += 1
        r = b - g_new @ x
    t_refine = time.perf_counter() - t0
    t0 = time.perf_counter()
    sparse_lu(g_new)
    return {"iterations": iterations, "refine_ms": 1e3 * t_refine,
            "lu_ms": 1e3 * (time.perf_counter() - t0),
            "displacement": float(np.abs(driver.u - prev["u"]).max())}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.06)
    ap.add_argument("--orderings-n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--no-refinement", action="store_true", help="the orderings alone")
    ap.add_argument("--boundary", choices=("walls", "periodic"), default="walls",
                    help="the samples of part 1 (part 2 always runs on the box)")
    args = ap.parse_args(argv)
    result: dict = {"orderings": {}, "solvers": {}}
    for n in args.orderings_n:
        driver = started(n, args.seed, args.boundary)
        rows = orderings(driver)
        result["orderings"][n] = rows
        for r in rows:
            print(f"N = {n}: {r['ordering']:<46} {r['ms']:9.2f} ms   fill {r['fill']}")
        result["solvers"][n] = other_solvers(driver)
        for r in result["solvers"][n]:
            print(f"N = {n}: {r['solver']:<30} factor {r['factor_ms']:9.2f} ms   solve "
                  f"{r['solve_ms']:7.3f} ms   solve with G^T {r['solve_t_ms']:7.3f} ms   "
                  f"residual {r['residual']:.1e}")
    out = result_path("gqsm_linear_algebra.json")
    if args.no_refinement:
        write_json(out, result)
        return result
    trials = refinement(started(args.n, args.seed), args.q_max)
    if not trials:
        print(f"no swapping move up to q = {args.q_max} (N = {args.n}): nothing to refine")
        result["refinement"] = {"n": args.n, "q_max": args.q_max, "moves": 0}
        write_json(out, result)
        return result
    it = np.array([t["iterations"] for t in trials])
    disp = np.array([t["displacement"] for t in trials])
    result["refinement"] = {
        "n": args.n, "q_max": args.q_max, "moves": len(trials),
        "iterations_median": float(np.median(it)), "iterations_p90": float(np.percentile(it, 90)),
        "refine_ms_median": float(np.median([t["refine_ms"] for t in trials])),
        "lu_ms_median": float(np.median([t["lu_ms"] for t in trials])),
        "displacement_median": float(np.median(disp))}
    r = result["refinement"]
    print(f"refinement over {r['moves']} swapping moves (N = {args.n}, q to {args.q_max}): "
          f"{r['iterations_median']:.0f} iterations (median, 90 % below "
          f"{r['iterations_p90']:.0f}), {r['refine_ms_median']:.2f} ms against a fresh LU's "
          f"{r['lu_ms_median']:.2f} ms; displacement per move {r['displacement_median']:.1e}")
    write_json(out, result)
    return result


if __name__ == "__main__":
    main()
