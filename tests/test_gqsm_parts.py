"""The pure functions of the parts of the GQSM package, each on a small case worked by
hand: the ratio test of a path step, iterative refinement, the jammed subset of a
rattler cluster; and the names the package exports."""

import os
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from granular.drivers import gqsm
from granular.drivers.gqsm.linalg import refined_solve, sparse_lu
from granular.drivers.gqsm.path import ratio_test
from granular.drivers.gqsm.rattlers import TOUCH_TOL, jammed_subset


def test_ratio_test_cuts_the_step_at_the_first_network_closure():
    """Closing network gaps (rate < 0, h > 0) reach 0 at h / -rate: the nearest one,
    5 % long, caps the step; opening gaps and k0 at its start (h = 0) do not."""
    h = np.array([0.3, 0.1, 0.0, 0.2])
    rate = np.array([-1.0, 1.0, -1.0, -0.5])  # reaches 0.3, -, (k0), 0.4
    assert ratio_test(h, rate, 1.0, 0.01, touch=False) == 1.05 * 0.3 + 1e-15
    assert ratio_test(h, rate, 0.2, 0.01, touch=False) == 0.2  # max_move comes first
    assert ratio_test(h, -rate, 1.0, 0.01, touch=False) == 1.05 * 0.1 + 1e-15


def test_ratio_test_pushes_touching_rattlers_and_never_steps_below_a_push():
    """A touching rattler closing caps the step at the push step; one ahead whose
    closure is nearer than a push step caps it no lower than the push step."""
    touching = ratio_test(np.array([0.5 * TOUCH_TOL]), np.array([-1.0]), 1.0, 0.01, True)
    assert touching == 0.01
    ahead = ratio_test(np.array([1e-3]), np.array([-1.0]), 1.0, 0.01, True)
    assert ahead == 0.01  # its reach 1.05e-3 is below the push step
    far = ratio_test(np.array([0.1]), np.array([-1.0]), 1.0, 0.01, True)
    assert far == 1.05 * 0.1 + 1e-15
    assert ratio_test(np.array([0.1]), np.array([1.0]), 1.0, 0.01, True) == 1.0  # opening


def test_refined_solve_reaches_the_residual_on_a_nearby_factorisation():
    """x += ref^-1 (b - M x) with ref the LU of M + 1e-3 I converges to M x = b (the error
    shrinks by about 1e-3 per iteration); with a poor ref, or no iteration, it gives up."""
    rng = np.random.default_rng(0)
    n = 40
    m = sp.random(n, n, density=0.1, random_state=1, format="csr") + 4.0 * sp.identity(n)
    b = rng.standard_normal(n)
    x = refined_solve(m, sparse_lu(m + 1e-3 * sp.identity(n)), b, np.zeros(n))
    assert x is not None and np.max(np.abs(b - m @ x)) <= 1e-13
    assert refined_solve(m, sparse_lu(m), b, np.zeros(n), iterations=0) is None
    assert refined_solve(m, sparse_lu(sp.identity(n, format="csr")), b, np.zeros(n)) is None


def resident_mb() -> float:
    """The process's resident memory now (Linux: /proc/self/statm), MiB."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="reads /proc/self/statm")
def test_klu_factors_are_freed_with_the_lu_that_holds_them():
    """KLU keeps its factors outside Python; an ensemble makes tens of thousands of LUs,
    so each must give its memory back when it is dropped (before, a run of N = 1936 grew
    to 22 GB and was killed). 300 LUs of a 60 x 60 grid hold about 2 MB each."""
    k = 60
    line = sp.diags([-1.0, 4.0, -1.0], [-1, 0, 1], shape=(k, k))
    m = (sp.kron(sp.identity(k), line)
         + sp.kron(sp.diags([-1.0, -1.0], [-1, 1], shape=(k, k)), sp.identity(k))).tocsc()
    size_mb = sparse_lu(m).nnz * 12 / 2**20  # a value and an index per entry
    before = resident_mb()
    for _ in range(300):
        lu = sparse_lu(m)
    del lu
    assert resident_mb() - before < 0.1 * 300 * size_mb


def test_jammed_subset_is_the_smallest_cluster_held_by_2k_plus_1_contacts():
    """Rattler 0 touches network disc 5, the wall -1 and rattler 1; rattler 1 touches
    network disc 6, the wall -2 and rattler 2. Alone, 0 has two holding contacts (needs
    3); with 1 the pair has five (2 * 2 + 1) and is jammed: the contact of 1 with rattler
    2, which can still move, does not hold it."""
    rattler = np.zeros(8, dtype=bool)
    rattler[[0, 1, 2]] = True
    ri = np.array([0, 0, 0, 1, 1, 1])
    rj = np.array([5, -1, 1, 6, -2, 2])
    touching = np.arange(6)
    discs, rows = jammed_subset(0, np.array([0, 1, 2]), touching, ri, rj, rattler)
    assert discs.tolist() == [0, 1] and rows.tolist() == [0, 1, 2, 3, 4]
    alone = np.array([0, 1, 2])  # with 1 replaced by a network disc: 0 alone
    rattler_alone = rattler.copy()
    rattler_alone[1] = False
    discs, rows = jammed_subset(0, np.array([0]), alone, ri, rj, rattler_alone)
    assert discs.tolist() == [0] and rows.tolist() == [0, 1, 2]
    loose = np.array([0, 1])  # two contacts only: nothing qualifies, inputs back
    discs, rows = jammed_subset(0, np.array([0]), loose, ri, rj, rattler)
    assert discs.tolist() == [0] and rows.tolist() == [0, 1]


@pytest.mark.parametrize("name", [
    "GQSMDriver", "MechanismError", "LimitError", "_Overshot", "Cascade", "KeptOrdering",
    "RowReplaced", "chord_newton", "sparse_lu", "next_vanishing_force", "nudge_ladder",
    "steepest_opening", "network_digest", "MOVES_PER_DISC", "OPENINGS", "NUDGE_PAIRS",
    "MAX_PUSH_TRIES", "TOUCH_TOL", "RECRUIT_TOL", "TRAP_TOL", "OVERSHOT_GAP", "FOLD_TOL"])
def test_the_names_of_the_former_module_are_still_exported(name):
    assert hasattr(gqsm, name)
