"""The factors of G_A updated across moves (granular/drivers/gqsm/updates.py): a
refactorisation at the new u with the swapped pairs as a Woodbury correction solves
the same systems as a fresh LU, a solve that misses its residual is redone on fresh
factors, and a run on updated factors finds the same events as one without."""

import numpy as np
import pytest

from granular import geometry
from granular.drivers.gqsm import GQSMDriver, sparse_lu, updates
from granular.loading.biaxial import Biaxial
from granular.prepare import prepare


@pytest.fixture(scope="module")
def driver() -> GQSMDriver:
    pk = prepare(64, seed=0)
    d = GQSMDriver()
    d.reset(pk, Biaxial.on(pk))
    return d


def lu_of(d: GQSMDriver, ai, aj):
    """The chain's LU of G for the network (ai, aj) (sorted by pair) at d.u."""
    return d.chain_lu(ai, aj)


def swapped_networks(d: GQSMDriver, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Networks after 1, 2, ... ``count`` pair swaps of A, each G regular."""
    i, j = geometry.find_pairs(d.radii, *geometry.split(d.u), 0.3)
    in_a = set(zip(d.ai.tolist(), d.aj.tolist(), strict=True))
    outside = [(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True) if (a, b) not in in_a]
    pairs = list(zip(d.ai.tolist(), d.aj.tolist(), strict=True))
    out = []
    for k in range(len(pairs)):
        for cand in outside:
            trial = sorted(pairs[:k] + pairs[k + 1:] + [cand])
            ai, aj = (np.array(x, dtype=np.int64) for x in zip(*trial, strict=True))
            try:
                sparse_lu(d.g_matrix(ai, aj))
            except RuntimeError:
                continue
            pairs, outside = trial, [c for c in outside if c != cand]
            out.append((ai, aj))
            break
        if len(out) == count:
            return out
    raise AssertionError("not enough regular swaps")


def test_updated_factors_solve_as_a_fresh_lu(driver):
    """After a fresh LU of A, each later network (1 to MAX_SWAPS swaps, the discs moved
    a little) gets a refactorised LU with a Woodbury correction; its solves with G and
    G^T agree with a fresh LU's to round-off; past MAX_SWAPS the chain starts again."""
    d = driver
    u0 = d.u.copy()
    chain = d._chain
    lu_of(d, d.ai, d.aj)  # begins a chain
    assert chain.fresh >= 1
    rng = np.random.default_rng(1)
    b = rng.normal(size=len(d.dofs))
    networks = swapped_networks(d, updates.SwapChain.MAX_SWAPS + 1)
    try:
        for m, (ai, aj) in enumerate(networks, start=1):
            d.u = u0 + 1e-4 * m * rng.normal(size=len(u0)) * np.r_[np.ones(len(u0) - 2), 0, 0]
            refactors = chain.refactors
            lu = lu_of(d, ai, aj)
            g = d.g_matrix(ai, aj)
            fresh = sparse_lu(g)
            for trans, mat in (("N", g), ("T", g.T)):
                x = lu.solve(b, trans)
                assert np.abs(mat @ x - b).max() <= 1e-11 * (1 + np.abs(x).max())
                assert np.allclose(x, fresh.solve(b, trans), rtol=1e-9, atol=1e-12)
            if m <= updates.SwapChain.MAX_SWAPS:
                assert chain.refactors == refactors + 1 and isinstance(lu, updates.ChainLU)
                assert len(lu.swapped.rows) == m
            else:
                assert chain.refactors == refactors  # too many swaps: a fresh LU
    finally:
        d.u = u0


def test_the_kept_pattern_gathers_the_entries_of_g_in_both_orders(driver):
    """KeptPattern: G's entry values at another u, gathered in the pattern of the first
    network, are G's CSR data and the CSC data that KLU refactorises (the pattern of
    sp.csc_matrix)."""
    d = driver
    cols, vals, ncol = geometry.rigidity_entries(d.radii, d.u, d.ai, d.aj, d._columns)
    pattern = updates.KeptPattern(geometry.rigidity_csr(cols, vals, ncol), cols)
    u = d.u + 1e-3 * np.random.default_rng(2).normal(size=len(d.u))
    g = geometry.rigidity_matrix(d.radii, u, d.ai, d.aj, d._columns)
    rows, csc = pattern.data(geometry.rigidity_values(u, d.ai, d.aj))
    np.testing.assert_allclose(rows, g.data, rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(csc, g.tocsc().data, rtol=0.0, atol=1e-15)
    assert abs(pattern.rows(rows) - g).max() <= 1e-15


def test_a_solve_that_misses_its_residual_is_redone_on_fresh_factors(driver, monkeypatch):
    d = driver
    lu_of(d, d.ai, d.aj)
    (ai, aj), = swapped_networks(d, 1)
    monkeypatch.setattr(updates, "RESIDUAL_TOL", 0.0)  # nothing passes
    lu = lu_of(d, ai, aj)
    misses = d._chain.misses
    b = np.ones(len(d.dofs))
    g = d.g_matrix(ai, aj)
    x = lu.solve(b, "T")
    assert d._chain.misses == misses + 1 and lu.lu is not None
    assert np.abs(g.T @ x - b).max() <= 1e-11 * (1 + np.abs(x).max())


def test_factors_handed_out_earlier_refuse_to_solve_once_the_chain_moves_on(driver):
    d = driver
    lu_of(d, d.ai, d.aj)
    (ai, aj), = swapped_networks(d, 1)
    old = lu_of(d, ai, aj)
    lu_of(d, ai, aj)  # refactorised in place for another G_A (here the same network)
    with pytest.raises(RuntimeError, match="another G_A"):
        old.solve(np.ones(len(d.dofs)))


def test_updated_factors_give_the_same_events(monkeypatch):
    """GQSM on prepare(144, 0) to q = 0.2 with the chain and with a fresh LU after every
    move: the same events (contacts lost and gained, moves), q within 1e-9 relative."""
    pk = prepare(144, seed=0)
    runs = {}
    for swaps in (updates.SwapChain.MAX_SWAPS, -1):
        monkeypatch.setattr(updates.SwapChain, "MAX_SWAPS", swaps)
        d = GQSMDriver()
        d.reset(pk, Biaxial.on(pk))
        events = [ev for q in np.arange(1, 201) * 1e-3 for ev in d.advance(float(q))]
        runs[swaps] = (events, d._chain.refactors)
    (ev_a, refactors), (ev_b, none) = runs.values()
    assert refactors > 0 and none == 0
    assert len(ev_a) == len(ev_b) >= 10
    for a, b in zip(ev_a, ev_b, strict=True):
        assert a.lost.tolist() == b.lost.tolist() and a.gained.tolist() == b.gained.tolist()
        assert a.iterations == b.iterations
        assert a.q == pytest.approx(b.q, rel=1e-9)
