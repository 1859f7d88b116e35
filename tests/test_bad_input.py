"""Bad input at every public entry point: an error of ours that names the problem, and
nothing changed (property-based, hypothesis).

Entry points: ``Packing`` and ``Packing.load``; the event-log readers; ``prepare``;
``isostaticity``; ``BiaxialEnv`` (constructor, ``reset``, ``step``); ``EventLog``; the
``granular`` command line. Example counts are kept small (``FEW``) so that the whole
file runs in a few seconds.
"""

import shutil
import sys

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from samples import relaxed_packing

from granular import prepare as prepare_fn
from granular.cli import main
from granular.env import BiaxialEnv
from granular.errors import FileFormatError, InputError, PackingError
from granular.events import Observer
from granular.io.eventlog import (
    SCHEMA_VERSION as LOG_VERSION,
)
from granular.io.eventlog import (
    EventLog,
    read_checkpoint,
    read_eventlog,
    read_header,
)
from granular.loading.biaxial import Biaxial
from granular.packing import SCHEMA_VERSION as PACKING_VERSION
from granular.packing import Packing
from granular.statics import isostaticity

FEW = settings(max_examples=20, deadline=None,
               suppress_health_check=[HealthCheck.function_scoped_fixture])
NON_FINITE = st.sampled_from([np.nan, np.inf, -np.inf])


@pytest.fixture(scope="module")
def pk() -> Packing:
    return relaxed_packing(36, 3)


@pytest.fixture(scope="module")
def files(tmp_path_factory, pk):
    """A packing file and the event log of a short GQSM run on it (10 steps)."""
    root = tmp_path_factory.mktemp("bad_input")
    sample = pk.save(root / "sample.h5")
    log = root / "run.h5"
    env = BiaxialEnv(pk, driver="gqsm", analysers=[EventLog(log)])
    env.reset()
    for _ in range(10):
        env.step(0.01)
    env.close()
    return {"sample": sample, "log": log, "root": root}


def _grid(n: int, spacing: float = 3.0, seed: int = 0):
    """n discs (radii in [0.25, 0.5]) on a square grid of the given spacing, no overlaps."""
    rng = np.random.default_rng(seed)
    m = int(np.ceil(np.sqrt(max(n, 1))))
    k = np.arange(n)
    pos = (np.stack([k % m, k // m], axis=1) + 0.5) * spacing
    return rng.uniform(0.25, 0.5, n), pos, np.array([m * spacing, m * spacing])


# --- packings -----------------------------------------------------------------------
@FEW
@given(field=st.sampled_from(["radii", "positions", "lengths"]), data=st.data(),
       bad=NON_FINITE)
def test_non_finite_values_name_the_disc_or_length(pk, field, data, bad):
    arrays = {"radii": pk.radii.copy(), "positions": pk.positions.copy(),
              "lengths": pk.lengths.copy()}
    a = arrays[field]
    i = data.draw(st.integers(0, len(a) - 1))
    if a.ndim == 2:
        a[i, data.draw(st.integers(0, 1))] = bad
    else:
        a[i] = bad
    with pytest.raises(PackingError, match="not finite") as err:
        Packing(**arrays)
    assert (f"L{i + 1}" if field == "lengths" else f"{field} of disc {i} ") in str(err.value)


@FEW
@given(i=st.integers(0, 35), r=st.floats(-1e300, 0.0, allow_nan=False))
def test_non_positive_radius(pk, i, r):
    radii = pk.radii.copy()
    radii[i] = r
    with pytest.raises(PackingError, match=f"radius of disc {i} is not positive"):
        Packing(radii, pk.positions, pk.lengths)


@FEW
@given(i=st.integers(0, 35), axis=st.integers(0, 1), high=st.booleans(),
       excess=st.floats(1e-4, 1e3))
def test_disc_outside_the_box(pk, i, axis, high, excess):
    pos = pk.positions.copy()
    r = pk.radii[i]
    pos[i, axis] = pk.lengths[axis] - r + excess if high else r - excess
    with pytest.raises(PackingError, match=f"disc {i} at .* is outside the box"):
        Packing(pk.radii, pos, pk.lengths)


@FEW
@given(n=st.integers(2, 12), data=st.data(), fraction=st.floats(0.01, 0.99))
def test_overlapping_discs_name_the_pair(n, data, fraction):
    radii, pos, lengths = _grid(n)
    i = data.draw(st.integers(0, n - 1))
    j = data.draw(st.integers(0, n - 1).filter(lambda k: k != i))
    d = (radii[i] + radii[j]) * (1.0 - fraction)  # centre distance: overlap by fraction
    side = 1.0 if pos[i, 0] + d + radii[j] < lengths[0] else -1.0
    pos[j] = pos[i] + [side * d, 0.0]
    Packing(radii, _grid(n)[1], lengths)  # the grid itself is fine
    a, b = sorted((i, j))
    with pytest.raises(PackingError, match=f"discs {a} and {b} overlap by"):
        Packing(radii, pos, lengths)


@pytest.mark.parametrize("n", [0, 1])
def test_fewer_than_two_discs(n):
    radii, pos, lengths = _grid(n)
    with pytest.raises(PackingError, match=f"at least 2 discs, got {n}"):
        Packing(radii, pos.reshape(n, 2), lengths)


SHAPES = {
    "positions (N,)": lambda r, p, L: (r, p.ravel(), L),
    "positions (N, 3)": lambda r, p, L: (r, np.c_[p, p[:, 0]], L),
    "positions (N, 2, 1)": lambda r, p, L: (r, p[:, :, None], L),
    "positions (N + 1, 2)": lambda r, p, L: (r, np.r_[p, p[:1]], L),
    "radii (N, 1)": lambda r, p, L: (r[:, None], p, L),
    "radii scalar": lambda r, p, L: (r[0], p, L),
    "lengths (3,)": lambda r, p, L: (r, p, np.r_[L, 1.0]),
    "lengths (1,)": lambda r, p, L: (r, p, L[:1]),
    "ragged positions": lambda r, p, L: (r, [list(x) for x in p[:-1]] + [[1.0]], L),
}
DTYPES = {
    "string radii": lambda r, p, L: (r.astype(str), p, L),
    "bool radii": lambda r, p, L: (np.ones(len(r), bool), p, L),
    "complex positions": lambda r, p, L: (r, p + 0j, L),
    "object None": lambda r, p, L: (np.r_[r[:-1], None], p, L),
    "bytes lengths": lambda r, p, L: (r, p, np.array([b"1", b"2"])),
    "dict radii": lambda r, p, L: ({"a": 1}, p, L),
}


@pytest.mark.parametrize("case", [*SHAPES, *DTYPES])
def test_wrong_shapes_and_dtypes(pk, case):
    make = {**SHAPES, **DTYPES}[case]
    r, p, L = make(pk.radii.copy(), pk.positions.copy(), pk.lengths.copy())
    with pytest.raises(PackingError, match="shape|rows|real numbers|not finite|\\(L1, L2\\)"):
        Packing(r, p, L)


@pytest.mark.parametrize("tol", [np.nan, -1e-3, np.inf, "x", None])
def test_bad_overlap_tolerance_and_metadata(pk, tol):
    with pytest.raises(PackingError, match="overlap_tol"):
        Packing(pk.radii, pk.positions, pk.lengths, overlap_tol=tol)
    with pytest.raises(PackingError, match="metadata must be a dict"):
        Packing(pk.radii, pk.positions, pk.lengths, metadata=[("a", tol)])


# --- HDF5 files ---------------------------------------------------------------------
LOADERS = {
    "packing": Packing.load,
    "eventlog": read_eventlog,
    "header": read_header,
    "checkpoint": read_checkpoint,
}


@FEW
@given(loader=st.sampled_from(sorted(LOADERS)), which=st.sampled_from(["sample", "log"]),
       fraction=st.floats(0.0, 0.9999))
def test_truncated_files(files, tmp_path, loader, which, fraction):
    raw = files[which].read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(raw[:int(len(raw) * fraction)])
    with pytest.raises(FileFormatError, match="not a readable HDF5 file"):
        LOADERS[loader](cut)


# HDF5 strings are UTF-8 without NUL (a lone surrogate cannot be stored at all)
TEXT = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=10)
FOREIGN_TREES = st.dictionaries(
    st.text("abcdefgh_", min_size=1, max_size=8),
    st.one_of(st.integers(-5, 5), st.floats(allow_nan=True), TEXT,
              st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=5)),
    max_size=6)


@settings(FEW, max_examples=8)
@given(loader=st.sampled_from(sorted(LOADERS)), datasets=FOREIGN_TREES, attrs=FOREIGN_TREES,
       schema=st.one_of(st.none(), TEXT))
def test_files_of_another_program(tmp_path, loader, datasets, attrs, schema):
    assume(schema not in ("granular.packing", "granular.eventlog"))
    path = tmp_path / "foreign.h5"
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f[k] = v
        for k, v in attrs.items():
            f.attrs[k] = v
        if schema is not None:
            f.attrs["schema"] = schema
    with pytest.raises(FileFormatError, match="not a granular"):
        LOADERS[loader](path)


@FEW
@given(loader=st.sampled_from(sorted(LOADERS)), junk=st.binary(max_size=2048))
def test_files_that_are_not_hdf5(tmp_path, loader, junk):
    path = tmp_path / "junk.h5"
    path.write_bytes(junk)
    with pytest.raises(FileFormatError, match="not a readable HDF5 file"):
        LOADERS[loader](path)


@FEW
@given(loader=st.sampled_from(sorted(LOADERS)), ahead=st.integers(1, 2**31))
def test_newer_schema(files, tmp_path, loader, ahead):
    which = "sample" if loader == "packing" else "log"
    path = tmp_path / "newer.h5"
    shutil.copy(files[which], path)
    with h5py.File(path, "r+") as f:
        current = PACKING_VERSION if loader == "packing" else LOG_VERSION
        f.attrs["schema_version"] = current + ahead
    with pytest.raises(FileFormatError, match=f"version {current + ahead} is newer"):
        LOADERS[loader](path)


def _set_attr(name, value, group="/"):
    return lambda f: f[group].attrs.__setitem__(name, value)


def _replace(name, make):
    def edit(f):
        del f[name]
        make(f, name)
    return edit


DAMAGE = {  # (file, edit, loader, expected message)
    "radii is a group": ("sample", _replace("radii", lambda f, k: f.create_group(k)),
                         "packing", "missing dataset 'radii'"),
    "radii are strings": ("sample", _replace("radii", lambda f, k: f.__setitem__(
        k, np.array([b"a"] * 36))), "packing", "real numbers"),
    "a radius is NaN": ("sample", lambda f: f["radii"].__setitem__(3, np.nan), "packing",
                        "radii of disc 3 is not finite"),
    "positions missing": ("sample", lambda f: f.__delitem__("positions"), "packing",
                          "missing dataset 'positions'"),
    "metadata not JSON": ("sample", _set_attr("metadata", "{oops"), "packing",
                          "metadata is not JSON"),
    "metadata a number": ("sample", _set_attr("metadata", 5), "packing",
                          "metadata is not JSON"),
    "metadata a list": ("sample", _set_attr("metadata", "[1, 2]"), "packing",
                        "not a JSON object"),
    "overlap_tol text": ("sample", _set_attr("overlap_tol", "x"), "packing",
                         "overlap_tol 'x' is not a number"),
    "packing version text": ("sample", _set_attr("schema_version", "x"), "packing",
                             "not an integer"),
    "log version text": ("log", _set_attr("schema_version", "x"), "eventlog",
                         "not an integer"),
    "committed beyond the rows": ("log", _set_attr("committed", [0, 10**6, 10**6, 0, 0],
                                                   "checkpoint"), "eventlog", "damaged"),
    "committed negative": ("log", _set_attr("committed", [0, -5, -1, 0, 0], "checkpoint"),
                           "eventlog", "malformed"),
    "committed slot missing": ("log", lambda f: f.__delitem__(
        f"checkpoint/slot{int(f['checkpoint'].attrs['committed'][0])}"), "checkpoint",
        "slot . is missing"),
    "committed slot 7": ("log", _set_attr("committed", [7, 3, 0, 0, 0], "checkpoint"),
                         "checkpoint", "malformed"),
    "no sample": ("log", lambda f: f.__delitem__("sample"), "eventlog", "no 'sample' group"),
    "no steps": ("log", lambda f: f.__delitem__("steps"), "eventlog", "missing dataset"),
    "diagnostics not JSON": ("log", lambda f: f["events/diagnostics"].resize((1,)) or
                             f["events/diagnostics"].__setitem__(0, "{x"), "eventlog",
                             "diagnostics are not JSON|damaged"),
    "driver_options not JSON": ("log", _set_attr("driver_options", "{x"), "header",
                                "driver_options is not JSON"),
    "sample of the log damaged": ("log", lambda f: f["sample/radii"].__setitem__(0, -1.0),
                                  "eventlog", "radius of disc 0 is not positive"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_damaged_contents(files, tmp_path, case):
    which, edit, loader, message = DAMAGE[case]
    path = tmp_path / "damaged.h5"
    shutil.copy(files[which], path)
    with h5py.File(path, "r+") as f:
        edit(f)
    before = path.read_bytes()
    with pytest.raises((FileFormatError, PackingError), match=message):
        LOADERS[loader](path)
    assert path.read_bytes() == before  # reading never writes


def test_missing_file_and_missing_group(files, tmp_path):
    for loader in LOADERS.values():
        with pytest.raises(FileFormatError, match="no such file"):
            loader(tmp_path / "absent.h5")
    for group in ("nope", 5, "radii"):
        with pytest.raises(FileFormatError, match="no group"):
            Packing.load(files["sample"], group=group)


# --- prepare, isostaticity ----------------------------------------------------------
BAD_PREPARE = st.one_of(
    st.tuples(st.just("n"), st.one_of(st.integers(-10**6, 1), st.floats(), st.text(max_size=3),
                                      st.booleans(), st.none())),
    st.tuples(st.just("seed"), st.one_of(st.integers(max_value=-1), st.floats(),
                                         st.just("0"))),
    st.tuples(st.just("p"), st.one_of(st.floats(max_value=0.0), NON_FINITE, st.just("x"))),
    st.tuples(st.just("phi0"), st.one_of(st.floats(0.451, 1e9), st.floats(-1e9, 0.0499),
                                         NON_FINITE)),
    st.tuples(st.sampled_from(["mixing_time", "mixing_speed", "k_n", "compaction_tol",
                               "trust"]), st.one_of(st.floats(max_value=0.0), NON_FINITE)),
    st.tuples(st.just("damping"), st.one_of(st.floats(-1e9, -1e-9), st.floats(10.001, 1e9))),
    st.tuples(st.sampled_from(["max_md_steps", "max_lp_steps", "max_attempts"]),
              st.one_of(st.integers(max_value=0), st.floats(1.0, 10.0), st.booleans())),
    st.tuples(st.just("no_such_option"), st.just(1.0)),
)


@FEW
@given(arg=BAD_PREPARE)
def test_prepare_refuses_before_any_work(monkeypatch, arg):
    module = sys.modules["granular.prepare"]  # the package attribute is the function

    def no_work(*a, **k):
        raise AssertionError("prepare started working on bad input")

    monkeypatch.setattr(module, "loose_state", no_work)
    name, value = arg
    kwargs = {"n": 16, "seed": 0, name: value}
    with pytest.raises(InputError, match=name):
        prepare_fn(kwargs.pop("n"), **kwargs)


@FEW
@given(p=st.one_of(st.floats(max_value=0.0), NON_FINITE))
def test_isostaticity_refuses_bad_pressure(pk, p):
    with pytest.raises(InputError, match="pressure p"):
        isostaticity(pk, p)


# --- the environment ----------------------------------------------------------------
def _options_strategy():
    bad_float = st.one_of(st.floats(max_value=0.0), NON_FINITE, st.text(max_size=3),
                          st.none())
    return st.one_of(
        st.tuples(st.just("max_dq"), bad_float),
        st.tuples(st.just("checkpoint_every_s"),
                  st.one_of(st.floats(max_value=-1e-300), st.just(float("nan")),
                            st.text(max_size=3), st.none(), st.booleans())),
        st.tuples(st.just("p"), bad_float),
        st.tuples(st.just("render_mode"), st.just("human")),
        st.tuples(st.just("driver"), st.text("xyz", min_size=1, max_size=4)),
        st.tuples(st.just("loading"), st.text("xyz", min_size=1, max_size=4)),
        st.tuples(st.just("driver_options"), st.one_of(st.just([1]), st.just("a=1"))),
        st.tuples(st.just("analysers"), st.one_of(st.just(5), st.just([object()]))),
        st.tuples(st.just("gqsm:" + "contact_tol"), bad_float),
        st.tuples(st.sampled_from(["gqsm:newton_tol", "gqsm:force_tol", "gqsm:max_move",
                                   "gqsm:margin"]), bad_float),
        st.tuples(st.just("gqsm:max_iterations"), st.integers(-10, 0)),
        st.tuples(st.just("gqsm:nonsense"), st.just(1)),
        st.tuples(st.sampled_from(["asd:cutoff", "asd:contact_tol", "asd:force_tol",
                                   "asd:rate_tol", "asd:tie_tol", "asd:idle_tol"]), bad_float),
        st.tuples(st.sampled_from(["asd:max_pivots", "asd:refactor_every"]),
                  st.one_of(st.integers(-10, 0), st.floats(1, 10), st.booleans())),
    )


@FEW
@given(opt=_options_strategy())
def test_env_options_out_of_range(pk, opt):
    key, value = opt
    kwargs: dict = {}
    if ":" in key:
        driver, name = key.split(":")
        kwargs = {"driver": driver, "driver_options": {name: value}}
        key = name
    else:
        kwargs = {key: value}
    with pytest.raises(InputError, match=key.rstrip("s") if key != "analysers" else
                       "analyser|Observer"):
        BiaxialEnv(pk, **kwargs)


@FEW
@given(n=st.one_of(st.integers(-5, 1), st.floats(), st.text(max_size=2)))
def test_env_without_sample_needs_a_disc_count(n):
    with pytest.raises(InputError, match="n must be an integer"):
        BiaxialEnv(None, n=n)


class _Counter(Observer):
    def __init__(self):
        self.calls = []

    def on_reset(self, snapshot):
        self.calls.append("reset")

    def on_event(self, event):
        self.calls.append("event")

    def on_step(self, record):
        self.calls.append("step")


@pytest.fixture(scope="module", params=["gqsm", "asd"])
def stepped_env(request, pk):
    """An environment after two good steps (module-scoped: built once per driver)."""
    counter = _Counter()
    env = BiaxialEnv(pk, driver=request.param, analysers=[counter], max_dq=0.02)
    env.reset()
    env.step(0.02)
    env.step(0.015)
    yield env, counter
    env.close()


def _state(env):
    return {k: v.copy() for k, v in env.checkpoint().items()}, env.q, env.step_index


def _same_state(a, b):
    (ca, qa, sa), (cb, qb, sb) = a, b
    assert ca.keys() == cb.keys() and qa == qb and sa == sb
    for k in ca:
        assert ca[k].dtype == cb[k].dtype and np.array_equal(ca[k], cb[k]), k


BAD_ACTIONS = st.one_of(
    NON_FINITE,
    NON_FINITE.map(lambda x: np.array([x])),
    st.floats(0.0200001, 1e308).flatmap(lambda x: st.sampled_from([x, -x])),
    st.text(max_size=4), st.booleans(), st.none(), st.complex_numbers(allow_nan=False),
    st.lists(st.floats(-0.01, 0.01), min_size=2, max_size=4).map(np.array),
    st.floats(-0.01, 0.01).map(lambda x: np.array([[x]])),
    st.just(np.array([], dtype=np.float64)), st.just({"dq": 0.01}),
)


@FEW
@given(action=BAD_ACTIONS)
def test_rejected_step_changes_nothing(stepped_env, action):
    env, counter = stepped_env
    before, calls = _state(env), list(counter.calls)
    with pytest.raises(InputError, match="dq"):
        env.step(action)
    _same_state(before, _state(env))
    assert counter.calls == calls  # no analyser heard of it


def test_a_good_step_after_rejections_is_unaffected(pk):
    """The state after bad actions then a step equals that of the step alone (bit for bit)."""
    runs = []
    for bad in ([], [np.nan, 1e300, "0.01", np.array([0.01, 0.01])]):
        env = BiaxialEnv(pk, driver="gqsm", max_dq=0.02)
        env.reset()
        for a in bad:
            with pytest.raises(InputError):
                env.step(a)
        env.step(0.02)
        runs.append(_state(env))
    _same_state(*runs)


BAD_CHECKPOINTS = {
    "missing keys": (lambda c: {k: v for k, v in c.items() if k != "env/q"}, "missing"),
    "q NaN": (lambda c: {**c, "env/q": np.array(np.nan)}, "env/q"),
    "step negative": (lambda c: {**c, "env/step": np.array(-3)}, "env/step"),
    "step a float": (lambda c: {**c, "env/step": np.array(2.5)}, "env/step"),
    "lengths0 cut": (lambda c: {**c, "env/lengths0": c["env/lengths0"][:1]}, "lengths0"),
    "lengths0 negative": (lambda c: {**c, "env/lengths0": -c["env/lengths0"]}, "lengths0"),
    "newer version": (lambda c: {**c, "env/version": np.array(99)}, "newer"),
    "not a mapping": (lambda c: [1, 2, 3], "mapping"),
}


@pytest.mark.parametrize("case", sorted(BAD_CHECKPOINTS))
def test_rejected_resume_changes_nothing(stepped_env, case):
    env, counter = stepped_env
    edit, message = BAD_CHECKPOINTS[case]
    before, calls = _state(env), list(counter.calls)
    with pytest.raises(InputError, match=message):
        env.reset(options={"checkpoint": edit(env.checkpoint())})
    _same_state(before, _state(env))
    assert counter.calls == calls


@pytest.mark.parametrize("driver", ["gqsm", "asd"])
def test_checkpoint_that_does_not_fit_the_driver(pk, driver):
    """Driver arrays of the wrong size: refused, and the environment will not step."""
    env = BiaxialEnv(pk, driver=driver)
    env.reset()
    env.step(0.01)
    ckpt = env.checkpoint()
    cut = {k: (v[:1] if k.startswith("driver/") and v.ndim else v) for k, v in ckpt.items()}
    with pytest.raises(InputError, match="checkpoint"):
        env.reset(options={"checkpoint": cut})
    with pytest.raises(InputError, match="reset"):
        env.step(0.01)
    env.reset(options={"checkpoint": ckpt})  # the good checkpoint still resumes
    assert env.q == 0.01


def test_reset_refuses_a_sample_that_is_no_equilibrium(pk):
    env = BiaxialEnv(pk, driver="gqsm")
    loose = Packing(*_grid(4))
    with pytest.raises(InputError, match="isostatic"):
        env.reset(options={"packing": loose})
    with pytest.raises(InputError, match="packing"):
        env.reset(options={"packing": "sample.h5"})
    with pytest.raises(InputError, match="unknown reset option"):
        env.reset(options={"pack": pk})


@pytest.mark.parametrize("kwargs, message", [
    ({"chunk": 0}, "chunk"), ({"chunk": 2.5}, "chunk"), ({"path": None}, "path"),
    ({"attrs": [("a", 1)]}, "attrs"), ({"attrs": {"schema": "x"}}, "reserved"),
    ({"attrs": {"x": object()}}, "cannot be stored"), ({"min_free": -1}, "min_free"),
    ({"min_free": 1e6}, "min_free"),
])
def test_eventlog_arguments(tmp_path, kwargs, message):
    kwargs = {"path": tmp_path / "log.h5", **kwargs}
    with pytest.raises(InputError, match=message):
        EventLog(**kwargs)
    assert not (tmp_path / "log.h5").exists()


def test_eventlog_refuses_to_overwrite(pk, files, tmp_path):
    path = tmp_path / "run.h5"
    shutil.copy(files["log"], path)
    before = path.read_bytes()
    env = BiaxialEnv(pk, analysers=[EventLog(path)])
    with pytest.raises(InputError, match="exists"):
        env.reset()
    assert path.read_bytes() == before


# --- the command line ---------------------------------------------------------------
CLI_CASES = {
    "run: missing sample": (["run", "{root}/absent.h5", "-o", "{out}"], "no such file"),
    "run: sample not HDF5": (["run", "{junk}", "-o", "{out}"], "not a readable HDF5"),
    "run: sample is an event log": (["run", "{log}", "-o", "{out}"], "not a granular packing"),
    "run: dq NaN": (["run", "{sample}", "--dq", "nan", "-o", "{out}"], "--dq"),
    "run: dq inf": (["run", "{sample}", "--dq", "inf", "-o", "{out}"], "--dq"),
    "run: dq 0": (["run", "{sample}", "--dq", "0", "-o", "{out}"], "--dq"),
    "run: dq negative": (["run", "{sample}", "--dq=-0.001", "-o", "{out}"], "--dq"),
    "run: q-max NaN": (["run", "{sample}", "--q-max", "nan", "-o", "{out}"], "--q-max"),
    "run: q-max negative": (["run", "{sample}", "--q-max", "-1", "-o", "{out}"], "--q-max"),
    "run: p NaN": (["run", "{sample}", "--p", "nan", "-o", "{out}"], "pressure p"),
    "run: p negative": (["run", "{sample}", "--p", "-2", "-o", "{out}"], "pressure p"),
    "run: unknown driver": (["run", "{sample}", "--driver", "nope", "-o", "{out}"],
                            "unknown driver 'nope'"),
    "run: unknown loading": (["run", "{sample}", "--loading", "nope", "-o", "{out}"],
                             "unknown loading path 'nope'"),
    "run: bad option": (["run", "{sample}", "--option", "max_move", "-o", "{out}"],
                        "KEY=VALUE"),
    "run: option out of range": (["run", "{sample}", "--option", "max_move=-1", "-o", "{out}"],
                                 "max_move"),
    "run: unknown option": (["run", "{sample}", "--option", "speed=2", "-o", "{out}"],
                            "no option"),
    "run: not an equilibrium": (["run", "{loose}", "-o", "{out}"], "isostatic"),
    "run: resume a truncated log": (["run", "{sample}", "--resume", "-o", "{cut}"],
                                    "not a readable HDF5"),
    "prepare: n 0": (["prepare", "--n", "0", "-o", "{out}"], "at least 2"),
    "prepare: n 1": (["prepare", "--n", "1", "-o", "{out}"], "at least 2"),
    "prepare: seed negative": (["prepare", "--n", "8", "--seed", "-1", "-o", "{out}"], "seed"),
    "prepare: p NaN": (["prepare", "--n", "8", "--p", "nan", "-o", "{out}"], "p must be"),
    "prepare: p 0": (["prepare", "--n", "8", "--p", "0", "-o", "{out}"], "p must be"),
    "info: missing": (["info", "{root}/absent.h5"], "no such file"),
    "info: foreign": (["info", "{other}"], "not a granular packing"),
}


@pytest.fixture(scope="module")
def cli_files(files):
    root = files["root"]
    junk = root / "junk.h5"
    junk.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 4)
    loose = Packing(*_grid(4)).save(root / "loose.h5")
    cut = root / "cut.h5"
    raw = files["log"].read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    other = root / "other.h5"  # an HDF5 file of someone else's
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2]
    return {"root": root, "junk": junk, "log": files["log"], "sample": files["sample"],
            "loose": loose, "cut": cut, "other": other}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_command_line_refusals(cli_files, tmp_path, capsys, case):
    argv, message = CLI_CASES[case]
    out = tmp_path / "out.h5"
    names = {**{k: str(v) for k, v in cli_files.items()}, "out": str(out)}
    argv = [a.format(**names) for a in argv] + (["--quiet"] if argv[0] != "info" else [])
    cut_before = cli_files["cut"].read_bytes()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("granular: error: ") and message in err, err
    assert not out.exists()
    assert cli_files["cut"].read_bytes() == cut_before


@pytest.mark.parametrize("argv", [
    ["run"], ["run", "s.h5"], ["run", "s.h5", "-o", "x.h5", "--dq", "abc"],
    ["prepare", "--n", "ten", "-o", "x.h5"], ["nonsense"], [],
])
def test_command_line_syntax_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    assert "usage: granular" in capsys.readouterr().err


# --- known gaps outside the files this suite's author may change --------------------
def _driver(name, **options):
    from granular import drivers

    d = drivers.get(name)(**options)
    loading = Biaxial.on(relaxed_packing(36, 3))
    return d, loading


# GQSMDriver.advance(nan or inf) also runs (for 10-20 s) instead of refusing: too slow for
# this suite, it is in the catalogue of benchmarks/reliability/catalogue.py instead.
REFUSED = {  # each raises InputError before any work
    "GQSMDriver option max_iterations=2.5": lambda: _driver("gqsm", max_iterations=2.5),
    "GQSMDriver option max_iterations='x'": lambda: _driver("gqsm", max_iterations="x"),
    "GQSMDriver option newton_tol=True": lambda: _driver("gqsm", newton_tol=True),
    "GQSMDriver.reset(q=nan)": lambda: (lambda d, L: d.reset(relaxed_packing(36, 3), L,
                                                             np.nan))(*_driver("gqsm")),
    "GQSMDriver.reset(None, loading)": lambda: (lambda d, L: d.reset(None, L))(
        *_driver("gqsm")),
    "ASDDriver.reset(packing, 'biaxial')": lambda: _driver("asd")[0].reset(
        relaxed_packing(36, 3), "biaxial"),
    "isostaticity(p='x')": lambda: isostaticity(relaxed_packing(36, 3), "x"),
    "isostaticity(q=nan)": lambda: isostaticity(relaxed_packing(36, 3), 1.0, np.nan),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_driver_and_statics_arguments_are_refused(case):
    with pytest.raises(InputError):
        REFUSED[case]()


@pytest.mark.parametrize("name", ["gqsm", "asd", "md"])
def test_advance_refuses_a_bad_target_before_any_work(name):
    driver, loading = _driver(name)
    with pytest.raises(InputError, match="reset"):
        next(driver.advance(0.1))                      # before reset
    driver.reset(relaxed_packing(36, 3), loading)      # one reset: MD's costs seconds
    before = driver.checkpoint()
    for q_target in [np.nan, np.inf, -np.inf, 1e300, "0.1", None]:
        with pytest.raises(InputError, match="q_target"):
            next(driver.advance(q_target))
        after = driver.checkpoint()
        assert before.keys() == after.keys()
        assert all(np.array_equal(before[k], after[k]) for k in before), q_target


@pytest.mark.parametrize("p", ["x", None, True, np.nan, np.inf, 0.0, -1.0, [1.0]])
def test_loading_path_refuses_a_bad_pressure(p):
    with pytest.raises(InputError, match="pressure p"):
        Biaxial(p)


@pytest.mark.parametrize("lengths0", [[1.0], [1.0, 2.0, 3.0], [1.0, np.nan], [0.0, 1.0],
                                      [[1.0, 1.0]], "ab", None])
def test_loading_path_refuses_bad_reference_lengths(lengths0):
    loading = Biaxial(1.0)
    with pytest.raises(InputError, match="lengths0"):
        loading.reset(lengths0)
    assert np.all(np.isnan(loading.lengths0))       # nothing changed


def test_loading_path_on_a_packing_takes_its_box_and_refuses_bad_arguments():
    pk = relaxed_packing(36, 3)
    loading = Biaxial.on(pk, 2.5)
    assert loading.p == 2.5 and np.array_equal(loading.lengths0, pk.lengths)
    f1, f2 = loading.wall_forces(0.0)  # F1 = p L2^0, F2 = p L1^0 at q = 0
    assert (f1, f2) == pytest.approx((2.5 * pk.lengths[1], 2.5 * pk.lengths[0]), rel=1e-15)
    with pytest.raises(InputError, match="pressure p"):
        Biaxial.on(pk, -1.0)
