"""Packing: validation of the arrays, derived quantities and the HDF5 round trip."""

import json
import re

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import granular
from granular import FileFormatError, InputError, Packing, PackingError
from granular.packing import SCHEMA, SCHEMA_VERSION, write_packing_group
from granular.tolerances import PACKING_OVERLAP_TOL

SPACING = 1.1  # lattice spacing of the test packings; discs have R in [0.25, 0.5]
JITTER = 0.04  # spacing - 2 JITTER >= 1: no overlap, every disc inside the box


def lattice(nx, ny, seed=0, n=None):
    """A valid packing: R in [0.25, 0.5] on a jittered nx x ny lattice (first n sites)."""
    rng = np.random.default_rng(seed)
    n = nx * ny if n is None else n
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    sites = np.stack([ix.ravel(), iy.ravel()], axis=1)[:n]
    pos = (sites + 0.5) * SPACING + rng.uniform(-JITTER, JITTER, size=(n, 2))
    radii = rng.uniform(0.25, 0.5, size=n)
    return radii, pos, np.array([nx * SPACING, ny * SPACING])


@st.composite
def lattice_packings(draw):
    """Random valid packings with arbitrary float bit patterns (for exact round trips)."""
    nx = draw(st.integers(1, 7))
    ny = draw(st.integers(1 if nx > 1 else 2, 7))
    n = draw(st.integers(2, nx * ny))
    radii = draw(hnp.arrays(np.float64, n, elements=st.floats(0.25, 0.5)))
    jitter = draw(hnp.arrays(np.float64, (n, 2), elements=st.floats(-JITTER, JITTER)))
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    sites = np.stack([ix.ravel(), iy.ravel()], axis=1)[:n]
    pos = (sites + 0.5) * SPACING + jitter
    stretch = draw(st.floats(1.0, 1.5))
    lengths = np.array([nx * SPACING * stretch, ny * SPACING])
    return radii, pos, lengths


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return (a.dtype == b.dtype == np.float64 and a.shape == b.shape
            and np.array_equal(a.view(np.uint64), b.view(np.uint64)))


def raises_packing_error(*patterns, **kwargs):
    """Build Packing(**kwargs), check it raises PackingError whose message has every pattern."""
    with pytest.raises(PackingError) as info:
        Packing(**kwargs)
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, InputError)
    for p in patterns:
        assert re.search(p, str(err)), f"{p!r} not in {str(err)!r}"
    return str(err)


# --------------------------------------------------------------------------------------
# HDF5 round trip


def test_round_trip_is_bitwise_exact_with_metadata(tmp_path):
    radii, pos, lengths = lattice(5, 4, seed=1)
    pos[3] += [1e-3 / 3.0, -1e-3 / 7.0]  # values with long binary expansions
    radii[3] = 1.0 / 3.0
    meta = {
        "seed": np.int64(12345),
        "pressure": np.float64(0.1) * 3,
        "f32": np.float32(0.1),
        "flag": np.bool_(True),
        "counts": np.arange(3, dtype=np.int32),
        "vector": np.array([1e-300, 2.0**-1022, 1.0 / 7.0]),
        "name": "isotropic compaction",
        "nested": {"k_n": 1e5, "list": [1, 2.5, "x", None]},
        "none": None,
        "tiny": 2.2250738585072014e-308,
    }
    p = Packing(radii, pos, lengths, meta)
    path = p.save(tmp_path / "sub" / "sample.h5")
    assert path == tmp_path / "sub" / "sample.h5" and path.exists()
    assert list(path.parent.iterdir()) == [path]  # the atomic-write temporary is gone
    q = Packing.load(path)
    assert same_bits(q.radii, p.radii) and same_bits(q.radii, radii)
    assert same_bits(q.positions, p.positions) and same_bits(q.positions, pos)
    assert same_bits(q.lengths, p.lengths)
    assert q.overlap_tol == p.overlap_tol
    want = {
        "seed": 12345,
        "pressure": float(np.float64(0.1) * 3),
        "f32": float(np.float32(0.1)),
        "flag": True,
        "counts": [0, 1, 2],
        "vector": [1e-300, 2.0**-1022, 1.0 / 7.0],
        "name": "isotropic compaction",
        "nested": {"k_n": 1e5, "list": [1, 2.5, "x", None]},
        "none": None,
        "tiny": 2.2250738585072014e-308,
    }
    assert q.metadata == want
    assert type(q.metadata["seed"]) is int and type(q.metadata["flag"]) is bool
    assert q.metadata["pressure"].hex() == float(meta["pressure"]).hex()
    assert [v.hex() for v in q.metadata["vector"]] == [v.hex() for v in meta["vector"]]


def test_file_attributes(tmp_path):
    p = Packing(*lattice(3, 3), metadata={"seed": 7})
    path = p.save(tmp_path / "s.h5")
    with h5py.File(path, "r") as f:
        attrs = dict(f.attrs)
        assert set(f.keys()) >= {"radii", "positions", "lengths"}
        assert f["radii"].dtype == np.float64 and f["radii"].shape == (9,)
        assert f["positions"].dtype == np.float64 and f["positions"].shape == (9, 2)
        assert f["lengths"].dtype == np.float64 and f["lengths"].shape == (2,)
    assert attrs["schema"] == SCHEMA == "granular.packing"
    assert int(attrs["schema_version"]) == SCHEMA_VERSION == 2
    assert attrs["boundary"] == "walls"
    assert attrs["granular_version"] == granular.__version__
    assert isinstance(attrs["units"], str) and "length" in attrs["units"]
    assert json.loads(attrs["metadata"]) == {"seed": 7}


# No subnormal metadata: once Taichi is initialised on the CPU the process flushes
# subnormals to zero, so even json.loads("5e-324") returns 0.0.
@settings(max_examples=60, deadline=None)
@given(data=lattice_packings(), seed=st.integers(-(2**63), 2**63 - 1),
       value=st.floats(allow_nan=False, allow_subnormal=False))
def test_round_trip_random_packings(tmp_path_factory, data, seed, value):
    radii, pos, lengths = data
    p = Packing(radii, pos, lengths, {"seed": np.int64(seed), "value": np.float64(value)})
    path = p.save(tmp_path_factory.mktemp("rt") / "p.h5")
    q = Packing.load(path)
    assert same_bits(q.radii, radii)
    assert same_bits(q.positions, pos)
    assert same_bits(q.lengths, lengths)
    assert q.metadata["seed"] == seed
    assert np.float64(q.metadata["value"]).view(np.uint64) == np.float64(value).view(np.uint64)
    assert q.n == p.n == len(radii)


def test_round_trip_in_a_group_of_a_larger_file(tmp_path):
    p1 = Packing(*lattice(3, 2, seed=1), metadata={"k": 1})
    p2 = Packing(*lattice(2, 4, seed=2), metadata={"k": 2})
    path = tmp_path / "many.h5"
    with h5py.File(path, "w") as f:
        write_packing_group(f.create_group("samples/0"), p1, granular.__version__)
        write_packing_group(f.create_group("samples/1"), p2, granular.__version__)
    for group, p in (("samples/0", p1), ("/samples/1", p2)):
        q = Packing.load(path, group=group)
        assert same_bits(q.positions, p.positions) and q.metadata == p.metadata
    with pytest.raises(FileFormatError, match="no group"):
        Packing.load(path, group="samples/2")
    with pytest.raises(FileFormatError, match="not a granular packing"):
        Packing.load(path)  # the root group of this file is not a packing


def test_save_overwrites_and_unstorable_metadata_leaves_no_file(tmp_path):
    path = tmp_path / "s.h5"
    Packing(*lattice(2, 2, seed=1)).save(path)
    p2 = Packing(*lattice(3, 1, seed=2))
    p2.save(path)
    assert same_bits(Packing.load(path).positions, p2.positions)
    bad = Packing(*lattice(2, 2), metadata={"obj": object()})
    with pytest.raises(PackingError, match="metadata"):
        bad.save(tmp_path / "bad.h5")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.h5"]


# --------------------------------------------------------------------------------------
# loading errors


def test_load_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="no such file"):
        Packing.load(tmp_path / "nope.h5")


@pytest.mark.parametrize("content", [b"", b"hello, this is not HDF5\n" * 50, b"\x89HDF\r\n"])
def test_load_non_hdf5_file(tmp_path, content):
    path = tmp_path / "x.h5"
    path.write_bytes(content)
    with pytest.raises(FileFormatError, match="not a readable HDF5 file") as info:
        Packing.load(path)
    assert isinstance(info.value, ValueError)


def test_load_directory(tmp_path):
    with pytest.raises(FileFormatError):
        Packing.load(tmp_path)


def test_load_file_of_another_program(tmp_path):
    radii, pos, lengths = lattice(2, 2)
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:  # same datasets, no schema attribute
        f["radii"], f["positions"], f["lengths"] = radii, pos, lengths
    with pytest.raises(FileFormatError, match="not a granular packing"):
        Packing.load(path)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = "someone.else"
    with pytest.raises(FileFormatError, match="someone.else"):
        Packing.load(path)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = np.bytes_(SCHEMA)  # a byte string is understood
    assert same_bits(Packing.load(path).positions, pos)


@pytest.mark.parametrize("version", [SCHEMA_VERSION + 1, 99])
def test_load_newer_schema_version(tmp_path, version):
    path = Packing(*lattice(2, 2)).save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = version
    with pytest.raises(FileFormatError, match=rf"version {version} is newer"):
        Packing.load(path)


def test_load_bad_schema_version_metadata_and_missing_dataset(tmp_path):
    path = Packing(*lattice(2, 2)).save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = "one"
    with pytest.raises(FileFormatError, match="schema_version"):
        Packing.load(path)
    path = Packing(*lattice(2, 2)).save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f.attrs["metadata"] = "{not json"
    with pytest.raises(FileFormatError, match="not JSON"):
        Packing.load(path)
    path = Packing(*lattice(2, 2)).save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        del f["positions"]
    with pytest.raises(FileFormatError, match="missing dataset"):
        Packing.load(path)


def test_load_truncated_file(tmp_path):
    path = Packing(*lattice(6, 6), metadata={"seed": 1}).save(tmp_path / "s.h5")
    data = path.read_bytes()
    assert len(data) > 2000
    bad = tmp_path / "cut.h5"
    for size in (8, 100, 512, len(data) // 2, len(data) - 100, len(data) - 1):
        bad.write_bytes(data[:size])
        with pytest.raises(FileFormatError):
            Packing.load(bad)
    bad.write_bytes(data)  # the untruncated copy loads
    assert same_bits(Packing.load(bad).radii, Packing.load(path).radii)


def test_load_of_invalid_content_is_a_packing_error(tmp_path):
    radii, pos, lengths = lattice(2, 2)
    path = Packing(radii, pos, lengths).save(tmp_path / "s.h5")
    with h5py.File(path, "a") as f:
        f["positions"][1, 0] = np.nan
    with pytest.raises(PackingError, match="disc 1"):
        Packing.load(path)


# --------------------------------------------------------------------------------------
# validation


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["radii", "positions"])
def test_non_finite_values_name_the_disc(field, value):
    radii, pos, lengths = lattice(3, 3)
    kwargs = {"radii": radii, "positions": pos, "lengths": lengths}
    bad = kwargs[field].copy()
    bad[5] = value
    kwargs[field] = bad
    raises_packing_error(rf"^{field} of disc 5 is not finite", **kwargs)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("index", [0, 1])
def test_non_finite_box_length(index, value):
    radii, pos, lengths = lattice(3, 3)
    lengths[index] = value
    raises_packing_error(rf"box length L{index + 1} is not finite",
                         radii=radii, positions=pos, lengths=lengths)


@settings(max_examples=60, deadline=None)
@given(data=lattice_packings(), where=st.integers(0, 10**6), column=st.integers(0, 1),
       value=st.sampled_from([np.nan, np.inf, -np.inf]), field=st.sampled_from(["r", "x"]))
def test_injected_non_finite_value_names_its_index(data, where, column, value, field):
    radii, pos, lengths = data
    k = where % len(radii)
    radii, pos = radii.copy(), pos.copy()
    if field == "r":
        radii[k] = value
        msg = rf"^radii of disc {k} is not finite"
    else:
        pos[k, column] = value
        msg = rf"^positions of disc {k} is not finite"
    raises_packing_error(msg, radii=radii, positions=pos, lengths=lengths)


@pytest.mark.parametrize("value", [0.0, -0.0, -0.3, -1e-300])
def test_non_positive_radius(value):
    radii, pos, lengths = lattice(3, 3)
    radii[4] = value
    raises_packing_error(r"radius of disc 4 is not positive",
                         radii=radii, positions=pos, lengths=lengths)


# (wall, disc on that side of the 3 x 3 lattice, axis, high side)
WALLS = [("x = L1", 5, 0, True), ("y = L2", 7, 1, True), ("x = 0", 3, 0, False),
         ("y = 0", 1, 1, False)]


@pytest.mark.parametrize("wall,k,axis,hi", WALLS)
def test_disc_outside_each_wall(wall, k, axis, hi):
    radii, pos, lengths = lattice(3, 3, seed=3)
    for over, ok in ((0.0, True), (1e-3, False), (0.2, False)):
        p = pos.copy()
        p[k, axis] = (lengths[axis] - radii[k] + over) if hi else (radii[k] - over)
        if ok:  # touching the wall is fine: the only fault below is the wall
            Packing(radii, p, lengths)
        else:
            raises_packing_error(rf"^disc {k} at .*outside the box \[0, {lengths[0]}\]",
                                 radii=radii, positions=p, lengths=lengths)


@pytest.mark.parametrize("wall,k,axis,hi", WALLS)
def test_wall_tolerance(wall, k, axis, hi):
    """A disc may cross a wall by up to overlap_tol * (largest diameter), not more."""
    radii, pos, lengths = lattice(3, 3, seed=4)
    radii[k] = 0.5  # the largest diameter is 1: the tolerance is overlap_tol
    tol = 1e-4
    for depth, ok in ((0.5 * tol, True), (3 * tol, False)):
        p = pos.copy()
        p[k, axis] = (lengths[axis] - radii[k] + depth) if hi else (radii[k] - depth)
        if ok:
            Packing(radii, p, lengths, overlap_tol=tol)
            with pytest.raises(PackingError, match="outside"):
                Packing(radii, p, lengths, overlap_tol=0.0)
        else:
            raises_packing_error(rf"disc {k} .*outside", radii=radii, positions=p,
                                 lengths=lengths, overlap_tol=tol)


def _pushed_together(radii, pos, a, b, overlap):
    """Move disc b along the line of centres so that a and b overlap by ``overlap``."""
    d = pos[b] - pos[a]
    n = d / np.linalg.norm(d)
    pos = pos.copy()
    pos[b] = pos[a] + n * (radii[a] + radii[b] - overlap)
    return pos


def test_overlap_beyond_tolerance_names_both_discs():
    radii, pos, lengths = lattice(4, 4, seed=5)
    pos = _pushed_together(radii, pos, 9, 5, 1e-3)
    msg = raises_packing_error(r"discs 5 and 9 overlap by 0.001",
                               radii=radii, positions=pos, lengths=lengths)
    assert "tolerance" in msg


def test_overlap_within_tolerance_is_accepted():
    radii, pos, lengths = lattice(4, 4, seed=6)
    dmax = 2 * radii.max()
    pos_ok = _pushed_together(radii, pos, 5, 6, 0.5 * PACKING_OVERLAP_TOL * dmax)
    p = Packing(radii, pos_ok, lengths)
    h = np.linalg.norm(p.positions[5] - p.positions[6]) - radii[5] - radii[6]
    assert -PACKING_OVERLAP_TOL * dmax < h < 0  # a genuine (tolerated) overlap
    pos_bad = _pushed_together(radii, pos, 5, 6, 2 * PACKING_OVERLAP_TOL * dmax)
    raises_packing_error(r"discs 5 and 6 overlap", radii=radii, positions=pos_bad,
                         lengths=lengths)
    # a looser tolerance accepts it, and the loaded file keeps that tolerance
    Packing(radii, pos_bad, lengths, overlap_tol=4 * PACKING_OVERLAP_TOL)


def test_coincident_discs():
    radii, pos, lengths = lattice(3, 3)
    pos[7] = pos[2]
    raises_packing_error(r"discs 2 and 7 overlap", radii=radii, positions=pos, lengths=lengths)


@settings(max_examples=40, deadline=None)
@given(data=lattice_packings(), pick=st.integers(0, 10**6), depth=st.floats(1e-5, 0.2))
def test_random_overlap_is_found(data, pick, depth):
    """Push a disc onto its nearest neighbour (a lattice neighbour): that pair is named."""
    radii, pos, lengths = data
    a = pick % len(radii)
    dist = np.linalg.norm(pos - pos[a], axis=1)
    dist[a] = np.inf
    b = int(np.argmin(dist))
    pos = _pushed_together(radii, pos, a, b, depth)
    raises_packing_error(rf"^discs {min(a, b)} and {max(a, b)} overlap by",
                         radii=radii, positions=pos, lengths=lengths)


@pytest.mark.parametrize("n", [0, 1])
def test_too_few_discs(n):
    raises_packing_error(rf"at least 2 discs, got {n}",
                         radii=np.full(n, 0.5), positions=np.full((n, 2), 0.5),
                         lengths=[2.0, 2.0])


@pytest.mark.parametrize("kwargs,pattern", [
    ({"radii": [[0.5, 0.5]]}, r"radii must have shape \(N\), got \(1, 2\)"),
    ({"radii": 0.5}, r"radii must have shape \(N\), got \(\)"),
    ({"positions": [0.5, 0.5, 1.5, 0.5]}, r"positions must have shape \(N, 2\), got \(4,\)"),
    ({"positions": [[0.5, 0.5, 0.0], [1.5, 0.5, 0.0]]},
     r"positions must have shape \(N, 2\), got \(2, 3\)"),
    ({"positions": np.zeros((2, 2, 1))}, r"positions must have shape \(N, 2\)"),
    ({"lengths": [2.0, 1.0, 1.0]}, r"lengths must be \(L1, L2\), got 3 values"),
    ({"lengths": 2.0}, r"lengths must be \(L1, L2\), got 1 values"),
    ({"positions": [[0.5, 0.5], [1.5, 0.5], [1.5, 1.5]]},
     r"positions has 3 rows but radii has 2 entries"),
    ({"radii": [0.5, 0.5, 0.5]}, r"positions has 2 rows but radii has 3 entries"),
    ({"lengths": [2.0, 0.0]}, r"box lengths must be positive"),
    ({"lengths": [-2.0, 1.0]}, r"box lengths must be positive"),
])
def test_wrong_shapes_and_sizes(kwargs, pattern):
    base = {"radii": [0.5, 0.5], "positions": [[0.5, 0.5], [1.5, 0.5]], "lengths": [2.0, 1.0]}
    Packing(**base)  # the base case is valid
    raises_packing_error(pattern, **{**base, **kwargs})


@pytest.mark.parametrize("kwargs", [
    {"radii": ["a", "b"]},
    {"radii": "0.5, 0.5"},
    {"radii": [0.5, {"r": 1}]},
    {"radii": np.array([0.5 + 0j, 0.5])},
    {"radii": [0.5 + 1j, 0.5]},
    {"positions": [[0.5, 0.5], [1.5]]},
    {"positions": [[0.5, 0.5], [1.5, object()]]},
    {"lengths": ["wide", "high"]},
    {"lengths": [[2.0], [1.0, 3.0]]},
    {"lengths": np.array([2.0 + 0.5j, 1.0])},
])
def test_non_numeric_input(kwargs):
    base = {"radii": [0.5, 0.5], "positions": [[0.5, 0.5], [1.5, 0.5]], "lengths": [2.0, 1.0]}
    field = next(iter(kwargs))
    raises_packing_error(rf"^{field} must be an array of real numbers", **{**base, **kwargs})


def test_missing_value_is_not_finite():
    raises_packing_error(r"radii of disc 1 is not finite", radii=[0.5, None],
                         positions=[[0.5, 0.5], [1.5, 0.5]], lengths=[2.0, 1.0])


@pytest.mark.parametrize("tol", [np.nan, np.inf, -1e-6, "loose"])
def test_bad_overlap_tolerance(tol):
    # coincident discs: a NaN tolerance used to switch the overlap check off
    raises_packing_error(r"overlap_tol", radii=[0.5, 0.5], positions=[[0.5, 0.5], [0.5, 0.5]],
                         lengths=[1.0, 1.0], overlap_tol=tol)


# --------------------------------------------------------------------------------------
# arrays, derived quantities, configuration vector


def test_arrays_are_read_only_copies():
    radii, pos, lengths = lattice(3, 2)
    p = Packing(radii, pos, lengths)
    radii[0] = 99.0
    pos[0] = -5.0
    lengths[0] = 0.1
    assert p.radii[0] != 99.0 and p.positions[0, 0] != -5.0 and p.lengths[0] != 0.1
    for a in (p.radii, p.positions, p.lengths):
        assert a.dtype == np.float64 and not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 1.0
    # integer and nested-list input is converted
    q = Packing([1, 1], [[1, 1], [3, 1]], [[4], [2]])
    assert q.radii.dtype == np.float64 and q.lengths.tolist() == [4.0, 2.0]


def test_packing_fraction_and_sizes():
    p = Packing([0.5, 0.5], [[0.5, 0.5], [1.5, 0.5]], [2.0, 1.0])
    assert p.packing_fraction == pytest.approx(np.pi / 4, rel=1e-15)
    q = Packing([0.5, 0.25, 0.25], [[0.5, 0.5], [1.25, 0.25], [1.25, 0.75]], [1.5, 1.0])
    assert q.packing_fraction == pytest.approx(np.pi * (0.25 + 2 * 0.0625) / 1.5, rel=1e-15)
    assert q.n == 3
    np.testing.assert_array_equal(q.diameters, [1.0, 0.5, 0.5])
    assert q.mean_diameter == pytest.approx(2.0 / 3.0, rel=1e-15)
    radii, pos, lengths = lattice(5, 5, seed=9)
    r = Packing(radii, pos, lengths)
    area = sum(np.pi * x * x for x in radii)
    assert r.packing_fraction == pytest.approx(area / (lengths[0] * lengths[1]), rel=1e-13)
    assert 0 < r.packing_fraction < np.pi / 4
    assert "n=25" in repr(r)


def test_dofs_layout_and_with_dofs_round_trip():
    radii, pos, lengths = lattice(3, 2, seed=10)
    p = Packing(radii, pos, lengths, metadata={"seed": 3, "stage": "a"})
    u = p.dofs
    assert u.shape == (2 * p.n + 2,)
    np.testing.assert_array_equal(u[0:2], pos[0])
    np.testing.assert_array_equal(u[2 * 5:2 * 5 + 2], pos[5])
    np.testing.assert_array_equal(u[-2:], lengths)
    q = p.with_dofs(u)
    assert q is not p
    assert same_bits(q.radii, p.radii) and same_bits(q.positions, p.positions)
    assert same_bits(q.lengths, p.lengths) and same_bits(q.dofs, u)
    assert q.metadata == p.metadata
    # a modified configuration, with updated metadata; the original is untouched
    v = u.copy()
    v[-2:] *= 1.25
    v[2 * 3] += 0.01
    r = p.with_dofs(v, stage="b", step=1)
    assert same_bits(r.dofs, v)
    assert r.lengths.tolist() == (lengths * 1.25).tolist()
    assert r.metadata == {"seed": 3, "stage": "b", "step": 1}
    assert p.metadata == {"seed": 3, "stage": "a"}
    assert same_bits(p.dofs, u)
    # the new configuration is validated too
    w = u.copy()
    w[-2] = 0.5 * lengths[0]  # wall 1 pushed through the discs
    with pytest.raises(PackingError, match="outside the box"):
        p.with_dofs(w)
    w = u.copy()
    w[2 * 4:2 * 4 + 2] = w[2 * 1:2 * 1 + 2]
    with pytest.raises(PackingError, match="discs 1 and 4 overlap"):
        p.with_dofs(w)
    with pytest.raises(PackingError, match="positions has 2 rows but radii has 6"):
        p.with_dofs(u[:6])
