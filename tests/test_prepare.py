"""granular.prepare: exact isostatic samples, reproducibility, input checks.

Every sample is checked twice: by :func:`granular.statics.isostaticity` and by
checks written here from the gaps and the rigidity matrix alone (own contact
detection, own rattler removal, dense linear algebra).
"""

from __future__ import annotations

import numpy as np
import pytest

from granular import InputError, geometry
from granular.packing import Packing
from granular.prepare import PrepareOptions, prepare
from granular.rigid import LPSolver, lp_step
from granular.statics import isostaticity

#: (n, seed) of the samples checked; N = 1024 is the paper's smallest size.
CASES = [(64, 0), (64, 1), (64, 2), (256, 0), (256, 1), (256, 2), (1024, 0)]

_cache: dict[tuple[int, int], tuple[Packing, dict]] = {}


def sample(n: int, seed: int) -> tuple[Packing, dict]:
    """prepare(n, seed) once per test session, with its stage statistics."""
    if (n, seed) not in _cache:
        stats: dict = {}
        _cache[n, seed] = prepare(n, seed, stats=stats), stats
    return _cache[n, seed]


def independent_checks(pk: Packing, p: float = 1.0) -> dict[str, float]:
    """The isostaticity checks from geometry.gaps / rigidity_matrix and dense algebra."""
    radii, u, n = pk.radii, pk.dofs, pk.n
    dmax = 2.0 * radii.max()
    i, j = geometry.find_pairs(radii, pk.positions, pk.lengths, 0.05)
    h = geometry.gaps(radii, u, i, j)
    contact = h < 1e-9 * dmax
    ci, cj, ch = i[contact], j[contact], h[contact]
    # rattlers: fewer than 3 contacts, removed until nothing changes
    alive = np.ones(n, bool)
    while True:
        keep = alive[ci] & ((cj < 0) | alive[np.maximum(cj, 0)])
        count = np.zeros(n, int)
        np.add.at(count, ci[keep], 1)
        np.add.at(count, cj[keep & (cj >= 0)], 1)
        dead = alive & (count < 3)
        if not dead.any():
            break
        alive &= ~dead
    keep = alive[ci] & ((cj < 0) | alive[np.maximum(cj, 0)])
    ci, cj, ch = ci[keep], cj[keep], ch[keep]
    discs = np.flatnonzero(alive)
    dofs = np.concatenate([np.stack([2 * discs, 2 * discs + 1], 1).ravel(), [2 * n, 2 * n + 1]])
    g = geometry.rigidity_matrix(radii, u, ci, cj).toarray()
    grad_w = np.zeros(2 * n + 2)
    grad_w[-2:] = p * pk.lengths[1], p * pk.lengths[0]  # F1 = p L2, F2 = p L1
    g_net = g[:, dofs]
    force_unit = p * 2.0 * radii.mean()
    out = {"n_prime": len(discs), "n_contacts": len(ci), "max_overlap": -min(h.min(), 0) / dmax,
           "max_gap": np.abs(ch).max() / dmax,
           "phi": np.pi * np.sum(radii**2) / np.prod(pk.lengths)}
    out["rank"] = np.linalg.matrix_rank(g_net) if g_net.shape[0] == g_net.shape[1] else -1
    if out["rank"] == len(ci):
        f = np.linalg.solve(g_net.T, grad_w[dofs])
        out["min_force"] = f.min() / force_unit
        out["residual"] = np.abs(g.T @ f - grad_w).max() / force_unit
    return out


@pytest.mark.parametrize("n,seed", CASES)
def test_prepare_is_exactly_isostatic(n, seed):
    pk, stats = sample(n, seed)
    rep = isostaticity(pk, 1.0)
    assert rep.isostatic, rep.failures
    assert rep.n_contacts == rep.n_required == 2 * rep.n_prime + 2
    assert rep.rank == rep.n_required
    assert rep.min_force > 0
    assert rep.force_residual <= 1e-10
    assert rep.max_overlap <= 1e-12 and rep.max_abs_gap <= 1e-12
    mine = independent_checks(pk)
    assert mine["n_prime"] == rep.n_prime
    assert mine["n_contacts"] == 2 * mine["n_prime"] + 2
    assert mine["rank"] == mine["n_contacts"]
    assert mine["min_force"] > 0
    assert mine["residual"] <= 1e-10
    assert mine["max_overlap"] <= 1e-12
    assert mine["max_gap"] <= 1e-12
    # packing fraction of fast-compressed frictionless polydisperse discs with walls;
    # loose bounds (walls lower it at small N), reported rather than tuned
    print(f"N={n} seed={seed}: phi={mine['phi']:.4f} N'={mine['n_prime']} "
          f"z={rep.coordination:.3f} rigid={stats['rigid_time']:.2f}s "
          f"LP={stats['lp_steps']} total={stats['total_time']:.2f}s")
    assert (0.76 if n < 256 else 0.78) <= mine["phi"] <= 0.87
    # isostatic: z = 4 + (4 - wall contacts) / N', the walls taking O(sqrt N) contacts
    assert 4.0 - 6.0 / np.sqrt(n) <= rep.coordination <= 4.0 + 4.0 / rep.n_prime


def test_same_seed_same_packing_bit_for_bit():
    first, _ = sample(256, 1)
    again = prepare(256, 1)
    for name in ("radii", "positions", "lengths"):
        a, b = getattr(first, name), getattr(again, name)
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), name
    other, _ = sample(256, 2)
    assert not np.array_equal(first.positions, other.positions)


def test_warm_started_lp_matches_scipy():
    """The highspy model (warm-started, forces = -row duals) agrees with scipy's linprog."""
    from samples import lattice_start

    radii, u = lattice_start(49, seed=5)
    grad_w = geometry.load_gradient(len(radii), (u[-1], u[-2]))
    solver = LPSolver(len(radii))
    for _ in range(6):  # a few SLP steps: the later ones are warm starts
        ref = lp_step(radii, u, grad_w, 0.03)
        mine = lp_step(radii, u, grad_w, 0.03, solver=solver)
        assert np.array_equal(ref[1], mine[1]) and np.array_equal(ref[2], mine[2])
        assert grad_w @ mine[0] == pytest.approx(grad_w @ ref[0], rel=1e-12, abs=1e-12)
        f_ref, f_mine = ref[3], mine[3]
        assert f_mine.min() >= -1e-9 * f_mine.max()
        assert np.allclose(f_mine, f_ref, atol=1e-8 * max(f_ref.max(), 1.0))
        # forces satisfy the LP's stationarity on the free unknowns
        g = geometry.rigidity_matrix(radii, u, mine[1], mine[2])
        free = np.abs(np.abs(mine[0]) - 0.03) > 1e-9
        assert np.abs((g.T @ f_mine - grad_w)[free]).max(initial=0.0) < 1e-8 * grad_w.max()
        u = u + mine[0]
    assert solver.last_iterations < 50  # near the end the previous basis is optimal


@pytest.fixture
def no_work(monkeypatch):
    """Make any start of the preparation fail loudly."""
    import importlib

    md = importlib.import_module("granular.kernels.md")
    module = importlib.import_module("granular.prepare")  # the package attribute is the function

    def boom(*args, **kwargs):
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr(md.MDEngine, "__init__", boom)
    monkeypatch.setattr(module, "loose_state", boom)
    monkeypatch.setattr(module, "mix", boom)


@pytest.mark.parametrize("kwargs", [
    {"n": 64, "p": float("nan")}, {"n": 64, "p": 0.0}, {"n": 64, "p": -1.0},
    {"n": 64, "p": float("inf")}, {"n": 64, "p": "one"}, {"n": 1}, {"n": 0}, {"n": -5},
    {"n": 64.0}, {"n": 2.5}, {"n": "64"}, {"n": True}, {"n": 64, "seed": -1},
    {"n": 64, "seed": 1.5}, {"n": 64, "seed": None},
    {"n": 64, "shake": 1.0}, {"n": 64, "phi0": 0.9}, {"n": 64, "phi0": float("nan")},
    {"n": 64, "k_n": -1e4}, {"n": 64, "k_n": float("inf")}, {"n": 64, "trust": 0.0},
    {"n": 64, "damping": -0.1}, {"n": 64, "max_attempts": 0}, {"n": 64, "max_md_steps": 2.5},
    {"n": 64, "mixing_time": "long"}, {"n": 64, "compaction_tol": True},
])
def test_bad_input_raises_before_any_work(no_work, kwargs):
    with pytest.raises(InputError):
        prepare(**kwargs)


def test_bad_options_object_raises_before_any_work(no_work):
    with pytest.raises(InputError):
        prepare(64, options=PrepareOptions(phi0=0.6))
    with pytest.raises(InputError):
        prepare(64, options={"phi0": 0.3})  # type: ignore[arg-type]
