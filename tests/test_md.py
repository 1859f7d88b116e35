"""Tests of the soft-contact MD engine granular.kernels.md (CPU, Taichi f64).

Kernels compile once per process per size class of engine (docs/md.md: every N up to
1024 shares one, for each path, team size, boundary and feature set), which costs
seconds against milliseconds of steps; the tests' engines (36 discs in a box of about
6, the lattices; 40 in 8 x 7, the random gases; 400 in the crushed gas) all belong to
that class.
"""

import hashlib

import numpy as np
import pytest
from samples import largest_energy_error

from granular.errors import InputError
from granular.kernels.md import MDEngine, MDState


def lattice(n_side: int, spacing: float = 1.0, seed: int = 0, rmin: float = 0.25,
            rmax: float = 0.5, jitter: float = 0.0):
    """Square lattice of n_side^2 discs, radii uniform in [rmin, rmax], in a fitting box."""
    rng = np.random.default_rng(seed)
    n = n_side * n_side
    radii = rng.uniform(rmin, rmax, n)
    g = (np.arange(n_side) + 0.5) * spacing
    xx, yy = np.meshgrid(g, g)
    pos = np.c_[xx.ravel(), yy.ravel()] + rng.uniform(-jitter, jitter, (n, 2))
    return radii, pos, np.array([n_side * spacing, n_side * spacing])


def brute_forces(radii, state: MDState, k_n: float, zeta: float):
    """All-pairs numpy reference of the contact law: (F (N, 2), F^c on walls 1, 2)."""
    x, v, lengths, wv = state.positions, state.velocities, state.lengths, state.wall_velocities
    m = np.pi * radii**2
    d = x[:, None, :] - x[None, :, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    np.fill_diagonal(dist, np.inf)
    delta = radii[:, None] + radii[None, :] - dist
    touch = delta > 0
    nrm = np.where(touch[..., None], d / np.where(touch, dist, 1.0)[..., None], 0.0)
    hdot = np.einsum("ijk,ijk->ij", v[:, None, :] - v[None, :, :], nrm)
    meff = m[:, None] * m[None, :] / (m[:, None] + m[None, :])
    fn = np.where(touch, np.maximum(k_n * delta - 2 * zeta * np.sqrt(meff * k_n) * hdot, 0), 0)
    force = np.einsum("ij,ijk->ik", fn, nrm)
    gw = 2 * zeta * np.sqrt(m * k_n)

    def wall(h, hd):
        return np.where(h < 0, np.maximum(-k_n * h - gw * hd, 0.0), 0.0)

    f1 = wall(lengths[0] - x[:, 0] - radii, wv[0] - v[:, 0])
    f2 = wall(lengths[1] - x[:, 1] - radii, wv[1] - v[:, 1])
    force[:, 0] += wall(x[:, 0] - radii, v[:, 0]) - f1
    force[:, 1] += wall(x[:, 1] - radii, v[:, 1]) - f2
    return force, np.array([f1.sum(), f2.sum()])


def digest(state: MDState) -> str:
    h = hashlib.sha256()
    for a in (state.positions, state.velocities, state.lengths, state.wall_velocities):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def energy_error(dt_factor: float, t_end: float, samples: int = 40) -> float:
    """max_t |E(t) - E(0)| for a compressed lattice whose contacts never open."""
    rng = np.random.default_rng(3)
    radii, pos, box = lattice(6, spacing=0.95, rmin=0.485, rmax=0.5)
    k_n = 1e4
    eng = MDEngine(radii, pos, box, k_n=k_n, dt_factor=dt_factor,
                   forces=(0.03 * k_n * box[1], 0.03 * k_n * box[0]))
    eng.set_state(velocities=rng.normal(0.0, 0.2, pos.shape))
    return largest_energy_error(eng, t_end, samples)[0]


def test_energy_error_is_second_order_in_dt():
    coarse, fine = energy_error(0.1, 0.5), energy_error(0.05, 0.5)
    assert 3.0 <= coarse / fine <= 5.5


def test_energy_drift_small_in_colliding_gas():
    rng = np.random.default_rng(1)
    radii, pos, box = lattice(6, spacing=1.0, jitter=0.1)
    eng = MDEngine(radii, pos, box, k_n=1e4, forces=(box[1], box[0]))
    eng.set_state(velocities=rng.normal(0.0, 1.0, pos.shape))
    e0 = eng.energies()
    scale = e0["kinetic"] + e0["elastic"]
    u_max = 0.0
    for _ in range(10):
        eng.run(500)
        e1 = eng.energies()
        u_max = max(u_max, e1["elastic"])
        assert abs(e1["total"] - e0["total"]) < 1e-3 * scale
    assert eng.rebuilds > 5
    assert u_max > 0   # collisions did happen


def test_fire_equilibrium_after_damped_compaction():
    radii, pos, box = lattice(6, seed=2)
    eng = MDEngine(radii, pos, box, damping=0.5, forces=(30 * box[1], 30 * box[0]))
    eng.set_state(velocities=np.random.default_rng(2).normal(0, 0.5, pos.shape))
    eng.run(8000)
    f1, f2 = box[1], box[0]   # p = 1 on the initial box
    eng.set_forces(f1, f2)
    ftol = 1e-7
    res = eng.fire(ftol, max_steps=200_000)
    assert res.converged and res.success, res.message
    assert res.max_force <= ftol and np.all(res.wall_imbalance <= ftol)
    r = eng.residuals()
    assert r["max_disc_force"] <= ftol and np.all(r["wall_imbalance"] <= ftol)
    assert r["kinetic"] == 0.0
    st = eng.state()
    force, fc = brute_forces(radii, st, eng.k_n, eng.damping)
    assert np.abs(force).max() <= 2 * ftol
    assert fc == pytest.approx([f1, f2], abs=2 * ftol)
    phi = np.pi * np.sum(radii**2) / np.prod(st.lengths)
    assert 0.75 < phi < 0.9
    # A small deviator increment, relaxed by damped MD this time.
    eng.set_forces(f1, 1.01 * f2)
    res2 = eng.relax(1e-3, max_steps=100_000, check_every=1000)
    assert res2.converged, res2
    assert eng.residuals()["max_disc_force"] <= 1e-3
    assert eng.state().lengths[1] < st.lengths[1]


@pytest.mark.parametrize("k_n", [1e2, 1e8])
def test_stable_at_extreme_stiffness(k_n):
    rng = np.random.default_rng(4)
    radii, pos, box = lattice(6, spacing=0.9, seed=4)   # overlapping start
    eng = MDEngine(radii, pos, box, k_n=k_n, damping=0.1, forces=(box[1], box[0]))
    eng.set_state(velocities=rng.normal(0.0, 1.0, pos.shape))
    e0 = eng.energies()["total"]
    for _ in range(6):
        eng.run(500)
        e = eng.energies()
        st = eng.state()
        assert np.all(np.isfinite(st.positions)) and np.all(np.isfinite(st.lengths))
        assert e["total"] <= e0 + 1e-3 * abs(e0)        # the dashpot only dissipates
        assert e["kinetic"] <= e0 - e["load"] + 1e-3 * abs(e0)


def determinism_run() -> MDState:
    rng = np.random.default_rng(5)
    radii, pos, box = lattice(6, spacing=1.0, seed=5, jitter=0.1)
    eng = MDEngine(radii, pos, box, damping=0.3, forces=(5 * box[1], 5 * box[0]))
    eng.set_state(velocities=rng.normal(0.0, 1.0, pos.shape))
    eng.run(3000)
    eng.fire(1e-9, max_steps=2000)
    return eng.state()


def test_bitwise_deterministic():
    """Twice in this process; tests/test_determinism.py compares with a fresh one."""
    a, b = determinism_run(), determinism_run()
    for name in ("positions", "velocities", "lengths", "wall_velocities"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def random_gas(n: int = 40, seed: int = 6):
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.25, 0.5, n)
    box = np.array([8.0, 7.0])
    pos = rng.uniform([0.1, 0.1], box - 0.1, (n, 2))   # overlaps, wall contacts included
    return radii, pos, box, rng.normal(0.0, 1.0, (n, 2))


def test_forces_match_brute_force():
    radii, pos, box, vel = random_gas()
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.3, forces=(3.0, 2.0))
    eng.set_state(velocities=vel, wall_velocities=np.array([0.3, -0.2]))
    for _ in range(3):
        st = eng.state()
        ref, ref_fc = brute_forces(radii, st, eng.k_n, eng.damping)
        force, fc = eng.forces()
        scale = np.abs(ref).max()
        assert scale > 1.0   # overlaps and wall contacts present
        assert np.abs(force - ref).max() <= 1e-12 * scale
        assert fc == pytest.approx(ref_fc, rel=1e-12, abs=1e-12 * scale)
        assert eng.residuals()["wall_forces"] == pytest.approx(ref_fc, rel=1e-12)
        eng.run(400)
    assert eng.rebuilds > 3


def numpy_verlet(radii, state: MDState, k_n: float, zeta: float, dt: float,
                 wall_mass: float, forces, nsteps: int) -> MDState:
    """Velocity Verlet of the whole system in numpy, all pairs (:func:`brute_forces`):
    kick dt/2, drift dt, forces at the half-step velocities, kick dt/2, for the discs
    and the mobile walls 1, 2 (M dV/dt = F^c - F)."""
    m = np.pi * radii[:, None] ** 2
    x, v = state.positions.copy(), state.velocities.copy()
    lengths, wv = state.lengths.copy(), state.wall_velocities.copy()
    applied = np.asarray(forces, dtype=float)
    f, fc = brute_forces(radii, MDState(x, v, lengths, wv), k_n, zeta)
    for _ in range(nsteps):
        v += 0.5 * dt * f / m
        wv += 0.5 * dt * (fc - applied) / wall_mass
        x += dt * v
        lengths += dt * wv
        f, fc = brute_forces(radii, MDState(x, v, lengths, wv), k_n, zeta)
        v += 0.5 * dt * f / m
        wv += 0.5 * dt * (fc - applied) / wall_mass
    return MDState(x, v, lengths, wv)


@pytest.mark.parametrize("kwargs", [{"threads": 1}, {"threads": 2}, {"serial": False}])
def test_trajectory_matches_numpy_velocity_verlet(kwargs):
    """A damped gas with overlaps and mobile walls: every kernel path follows the numpy
    integration step for step (to round-off, which chaos amplifies slowly here)."""
    radii, pos, box, vel = random_gas(n=40, seed=9)
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.3, forces=(3.0, 2.0), **kwargs)
    eng.set_state(velocities=vel, wall_velocities=np.array([0.3, -0.2]))
    start = eng.state()
    eng.run(150)
    eng.run(50)   # a second batch starts from the fused state of the first
    ref = numpy_verlet(radii, start, eng.k_n, eng.damping, eng.dt, eng.wall_mass,
                       eng.applied_forces, 200)
    got = eng.state()
    assert eng.rebuilds > 20   # the lists were rebuilt many times along the way
    for name in ("positions", "velocities", "lengths", "wall_velocities"):
        moved = np.abs(ref[name] - start[name]).max()
        assert moved > 1.0, name
        assert np.abs(got[name] - ref[name]).max() <= 1e-9 * moved, name


def test_neighbour_overflow_grows_and_changes_nothing():
    radii, pos, box, vel = random_gas(seed=7)
    runs = []
    for cap in (1, 24):
        eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.2, forces=(3.0, 2.0),
                       neighbour_capacity=cap)
        eng.set_state(velocities=vel)
        eng.run(1500)
        runs.append((eng.state(), eng.neighbour_capacity))
        del eng   # the next engine takes its kernel holder (docs/md.md)
    (small, grown), (big, _) = runs
    assert grown > 1
    assert np.array_equal(small.positions, big.positions)
    assert np.array_equal(small.lengths, big.lengths)


def test_parallel_path_matches_serial_path():
    radii, pos, box, vel = random_gas(n=40, seed=8)
    states = []
    for serial in (True, False):
        eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.2, forces=(3.0, 2.0),
                       serial=serial)
        assert eng.serial is serial
        eng.set_state(velocities=vel)
        eng.run(600)
        states.append(eng.state())
    assert np.array_equal(states[0].positions, states[1].positions)


def test_two_disc_collision_contact_time_and_restitution():
    radii = np.array([0.5, 0.3])
    m = np.pi * radii**2
    meff = m[0] * m[1] / (m[0] + m[1])
    k_n, gap0, u = 1e4, 0.05, 2.0
    t_contact = np.pi * np.sqrt(meff / k_n)
    pos = np.array([[4.0, 5.0], [4.0 + 0.8 + gap0, 5.0]])
    eng = MDEngine(radii, pos, np.array([10.0, 10.0]), k_n=k_n, walls_mobile=False,
                   dt=t_contact / 500)
    v0 = np.array([[u * m[1] / (m[0] + m[1]), 0.0], [-u * m[0] / (m[0] + m[1]), 0.0]])
    eng.set_state(velocities=v0)
    t_end = gap0 / u + t_contact + 0.02
    nsteps = int(round(t_end / eng.dt))
    eng.run(nsteps)
    st = eng.state()
    rel_v = st.velocities[1, 0] - st.velocities[0, 0]
    assert rel_v == pytest.approx(u, rel=1e-5)           # e = 1 without damping
    assert np.abs(m @ st.velocities).max() < 1e-12       # momentum kept
    gap = st.positions[1, 0] - st.positions[0, 0] - 0.8
    measured = nsteps * eng.dt - gap0 / u - gap / u       # time spent in contact
    assert measured == pytest.approx(t_contact, rel=1e-3)
    assert np.array_equal(st.lengths, [10.0, 10.0])        # walls held


def test_single_disc_exact_equilibrium_overlap():
    radius, k_n, f1, f2 = 0.5, 1e4, 3.0, 5.0
    eng = MDEngine(np.array([radius]), np.array([[0.5, 0.5]]), np.array([1.0, 1.0]),
                   k_n=k_n, forces=(f1, f2))
    res = eng.fire(1e-10, max_steps=100_000)
    assert res.converged, res
    st = eng.state()
    # k delta = F on both sides: x = R - F1/k, L1 = 2R - 2 F1/k (same along y).
    assert st.positions[0] == pytest.approx([radius - f1 / k_n, radius - f2 / k_n], abs=1e-12)
    assert st.lengths == pytest.approx([2 * radius - 2 * f1 / k_n,
                                        2 * radius - 2 * f2 / k_n], abs=1e-12)
    e = eng.energies()
    assert e["elastic"] == pytest.approx((f1**2 + f2**2) / k_n, rel=1e-9)
    # Damped MD finds the same state (on the first engine's kernels, once it is gone).
    del eng
    eng2 = MDEngine(np.array([radius]), np.array([[0.5, 0.5]]), np.array([1.0, 1.0]),
                    k_n=k_n, forces=(f1, f2), damping=0.7)
    res2 = eng2.relax(1e-9, check_every=500)
    assert res2.converged, res2
    assert eng2.state().lengths == pytest.approx(st.lengths, abs=1e-12)


def test_host_boundary_and_switches():
    radii, pos, box = lattice(6)
    eng = MDEngine(radii, pos, box, forces=(1.0, 2.0), walls_mobile=False, damping=0.1,
                   wall_kicks=True)
    assert eng.n == 36 and eng.steps_done == 0 and eng.dt > 0
    assert eng.applied_forces == (1.0, 2.0) and not eng.walls_mobile
    assert eng.wall_mass == pytest.approx(np.pi * np.sum(radii**2) / 6)   # / sqrt(N)
    eng.set_state(velocities=np.ones((36, 2)))
    eng.run(200)
    assert eng.steps_done == 200
    assert np.array_equal(eng.state().lengths, box)
    eng.set_walls_mobile(True)
    eng.set_forces(50.0, 50.0)
    eng.set_state(velocities=np.zeros((36, 2)))   # no contacts: the walls fall inward
    eng.run(200)
    st = eng.state()
    assert np.all(st.lengths < box) and np.all(st.wall_velocities < 0)
    eng.set_damping(0.0)
    assert eng.damping == 0.0
    eng.set_state(st)
    assert np.array_equal(eng.state().positions, st.positions)
    assert np.array_equal(dict(st)["lengths"], st["lengths"])
    eng.set_state(**st)
    assert np.array_equal(eng.radii, radii)
    with pytest.raises(InputError):
        eng.set_state(positions=np.zeros((3, 2)))
    with pytest.raises(InputError):
        MDEngine(radii, pos, box, k_n=-1.0)
    with pytest.raises(InputError):
        MDEngine(radii, pos[:3], box)
    with pytest.raises(InputError):
        eng.run(-1)


def dense_gas(n: int = 400, seed: int = 3):
    """n discs at packing fraction ~0.7 with overlaps, wall contacts and random velocities."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.25, 0.5, n)
    side = np.sqrt(n * 0.7)
    box = np.array([1.1 * side, side])
    pos = rng.uniform([0.1, 0.1], box - 0.1, (n, 2))
    return radii, pos, box, rng.normal(0.0, 1.0, (n, 2))


def test_team_kernel_matches_one_thread():
    """The multi-thread MD batches give the bits of the one-thread kernel.

    A dilute gas crushed by the mobile walls (the lists overflow and grow inside team
    batches, the second time past the rows of their field, which is then replaced),
    with the dashpot on, then a short batch and a FIRE stretch, which share the
    neighbour lists with the team.
    """
    from granular.kernels.md import NEIGHBOUR_CAPACITY, _cpu_threads

    if _cpu_threads() < 2:
        pytest.skip("one CPU thread: no team to compare")
    radii, pos, box, vel = dense_gas()
    runs = []
    for threads in (1, 2):
        eng = MDEngine(radii, 2.5 * pos, 2.5 * box, k_n=1e3, damping=0.3,
                       forces=(2e4, 2e4), neighbour_capacity=2, threads=threads)
        assert eng.threads == threads
        eng.set_state(velocities=vel)
        grown = []
        eng.run(100)
        grown.append(eng.neighbour_capacity)
        eng.run(80)
        grown.append(eng.neighbour_capacity)
        eng.set_forces(3.0, 2.0)
        eng.run(7)
        eng.fire(1e-3, max_steps=150)
        eng.run(50)
        runs.append((eng.state(), eng.energies(), grown, eng._team_fallbacks))
    (one, e1, _, _), (two, e2, grown, fallbacks) = runs
    # overflows during the run, not only at the start; the second past the field's rows
    assert grown[1] > NEIGHBOUR_CAPACITY >= grown[0] > 2
    assert fallbacks < 4, "the team never gathered (machine overloaded?)"
    for name in ("positions", "velocities", "lengths", "wall_velocities"):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name
    assert e1 == e2


def test_adaptive_team_that_gives_up_changes_no_bits(monkeypatch):
    """A default (adaptive) team leaves a batch early when it spins too much."""
    from granular.kernels.md import policy

    if policy._cpu_threads() < 2:
        pytest.skip("one CPU thread: no team")
    monkeypatch.setattr(policy, "TEAM_MIN_DISCS", 100)
    # budget: 1 spin per step, no slack (any wait in a barrier ends the launch)
    monkeypatch.setattr(policy._TeamPolicy, "budget", lambda self, *args: (1, 0))
    # the gas of test_team_kernel_matches_one_thread: its kernels (size class), compiled
    radii, pos, box, vel = dense_gas()
    states = []
    for threads in (1, None):
        eng = MDEngine(radii, 2.5 * pos, 2.5 * box, k_n=1e3, damping=0.2, forces=(3.0, 2.0),
                       neighbour_capacity=2, threads=threads)
        eng.set_state(velocities=vel)
        for _ in range(4):
            eng.run(policy.TEAM_MIN_STEPS + 50)
        states.append(eng.state())
    assert eng.threads == 2 and eng._team_gave_up + eng._team_fallbacks >= 1
    assert np.array_equal(states[0].positions, states[1].positions)
    assert np.array_equal(states[0].velocities, states[1].velocities)
    assert np.array_equal(states[0].lengths, states[1].lengths)


def test_threads_must_be_a_positive_integer():
    radii, pos, box = lattice(2)
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(InputError, match="threads"):
            MDEngine(radii, pos, box, threads=bad)


REUSE_SCENARIO = '''
import hashlib
import numpy as np
from granular.kernels.md import MDEngine


def reuse_scenario(keep=None, side=6) -> str:
    """Digest of a run of side^2 discs with mobile walls, list overflows (capacity 2) and
    FIRE; the engine is appended to ``keep`` if given (kept alive)."""
    rng = np.random.default_rng(11)
    g = (np.arange(side) + 0.5) * 1.0
    xx, yy = np.meshgrid(g, g)
    pos = np.c_[xx.ravel(), yy.ravel()] + rng.uniform(-0.2, 0.2, (side * side, 2))
    radii = rng.uniform(0.3, 0.5, side * side)
    box = np.array([side * 1.0, side * 1.0])
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.3, forces=(4 * box[1], 4 * box[0]),
                   neighbour_capacity=2)
    eng.set_state(velocities=rng.normal(0.0, 0.3, pos.shape))
    eng.run(400)
    eng.fire(1e-3, max_steps=300)
    if keep is not None:
        keep.append(eng)
    s = eng.state()
    h = hashlib.sha256()
    for a in (s.positions, s.velocities, s.lengths, s.wall_velocities, *eng.forces()):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest() + f" {eng.neighbour_capacity} {eng.rebuilds}"
'''


def _recording(compiled: list):
    """Taichi's ``_get_tree_and_ctx``, which it calls for each kernel it compiles (and for
    each Taichi function inlined into one), appending the name of each kernel."""
    from taichi.lang import kernel_impl

    build = kernel_impl._get_tree_and_ctx

    def record(*args, **kwargs):
        if isinstance(args[0], kernel_impl.Kernel):
            compiled.append(args[0].func.__name__)
        return build(*args, **kwargs)

    return record


def test_an_engine_of_a_shape_seen_before_compiles_nothing_and_gives_the_same_bits(
        monkeypatch):
    """Kernels compile once per process per shape (docs/md.md): an engine of a shape
    seen before, made once the others are collected, takes a kernel holder from the
    pool and compiles no kernel (but, at its first reuse, the one that clears a holder);
    two engines alive together have holders of their own;
    each runs the trajectory of a fresh process bit for bit."""
    import gc
    import subprocess
    import sys

    from taichi.lang import kernel_impl

    from granular.kernels.md import engine

    scope: dict = {}
    exec(REUSE_SCENARIO, scope)
    alive: list = []
    first = scope["reuse_scenario"](alive)
    beside = scope["reuse_scenario"](alive)   # while the first is alive
    assert alive[0]._holder is not alive[1]._holder
    del alive[:]
    gc.collect()
    assert sum(engine.pooled_holders().values()) >= 2
    compiled = []
    monkeypatch.setattr(kernel_impl, "_get_tree_and_ctx", _recording(compiled))
    second = scope["reuse_scenario"]()
    third = scope["reuse_scenario"]()
    # only the kernel that clears a holder, once, at the holder's first reuse
    assert len(compiled) <= 1 and set(compiled) <= {"_clear"}
    assert int(first.split()[1]) > 2   # the lists grew, in both runs
    fresh = subprocess.run([sys.executable, "-c", REUSE_SCENARIO + "print(reuse_scenario())"],
                           capture_output=True, text=True, check=True).stdout.strip()
    assert first == beside == second == third == fresh


def test_engines_of_other_sizes_in_a_size_class_compile_nothing_and_keep_their_bits(
        monkeypatch):
    """N and the list capacity are run-time values of the kernels (docs/md.md): after
    engines of 36 and 25 discs, engines of 16, 25 and 36 discs (lists grown from 2
    slots, each) take holders from the pool, compile no kernel, and each repeats the
    bits of its own N run on a new holder."""
    import gc

    from taichi.lang import kernel_impl

    scope: dict = {}
    exec(REUSE_SCENARIO, scope)
    run = scope["reuse_scenario"]
    alive: list = []
    before = {side: run(alive, side) for side in (6, 5)}   # two holders of the class
    assert alive[0]._holder._key == alive[1]._holder._key
    del alive[:]
    gc.collect()
    run(side=4)   # a first reuse of each holder compiles its clearing kernel
    run(side=4)
    compiled = []
    monkeypatch.setattr(kernel_impl, "_get_tree_and_ctx", _recording(compiled))
    after = {side: run(side=side) for side in (4, 6, 5)}
    assert compiled == []
    assert after[6] == before[6] and after[5] == before[5]
    assert int(after[4].split()[1]) > 2   # the lists grew
