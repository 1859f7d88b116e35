"""Increment and fixed-Delta-q analysers: live events, event logs and HDF5 output agree."""

import numpy as np
import pytest

from granular.analysis.fixed import (
    FixedIncrements,
    Windows,
    above_floor,
    lag1_above,
    pooled,
    read_fixed,
    windows,
)
from granular.analysis.increments import (
    Increments,
    SampleIncrements,
    lag_correlation,
    merge_zero_width,
    read_increments,
)
from granular.env import BiaxialEnv
from granular.errors import InputError
from granular.io.eventlog import EventLog, read_eventlog

STEPS = 12  # toy events every 0.01 in q, steps of 0.01: one event per step


def _run(packing, tmp_path, analysers, spacing=0.01, dq=0.01, steps=STEPS):
    log = EventLog(tmp_path / "run.h5")
    env = BiaxialEnv(packing, driver="toy", driver_options={"spacing": spacing},
                     analysers=[log, *analysers], max_dq=0.05)
    env.reset()
    events = []
    for _ in range(steps):
        events += env.step(dq)[4]["events"]
    final = env.loading.strains(env.packing.lengths)
    env.close()
    return events, final, tmp_path / "run.h5"


def test_columns_are_the_events_and_the_log_agrees(toy, small_packing, tmp_path):
    inc = Increments()
    events, final, path = _run(small_packing, tmp_path, [inc])
    (s,) = inc.results.samples
    assert s.n == small_packing.n and s.driver == "toy" and s.n_events == len(events) == STEPS
    for name in ("q", "dq", "deps11", "deps22", "deps_v", "dW"):
        assert np.array_equal(s.columns[name], [getattr(e, name) for e in events]), name
    assert np.array_equal(s.c, [e.n_lost for e in events])
    # the staircase ends at the final strain and the increments sum to it
    assert s.steps_eps22[-1] == pytest.approx(final.eps22, abs=1e-15)
    assert s.deps22.sum() == pytest.approx(final.eps22, rel=1e-12)
    # the same columns rebuilt from the event log on disk
    back = read_eventlog(path).increments()
    for name in ("q", "dq", "deps22", "dW", "c", "gained"):
        assert np.array_equal(back.columns[name], s.columns[name]), name
    assert np.array_equal(back.steps_q, s.steps_q)
    assert np.array_equal(back.steps_eps22, s.steps_eps22)
    # and the HDF5 output of the analyser round-trips
    (again,) = read_increments(inc.write(tmp_path / "inc.h5"))
    assert all(np.array_equal(again.columns[k], s.columns[k]) for k in s.columns)


def test_every_reset_starts_a_sample(toy, small_packing, tmp_path):
    inc = Increments()
    env = BiaxialEnv(small_packing, driver="toy", analysers=[inc], max_dq=0.05)
    for steps in (3, 5):
        env.reset()
        for _ in range(steps):
            env.step(0.01)
    env.close()
    assert [s.n_events for s in inc.results.samples] == [3, 5]
    assert inc.results.n_events == 8


def test_lag_correlation_on_known_sequences():
    rng = np.random.default_rng(0)
    x = rng.exponential(size=4000)
    # i.i.d.: lag-1 rank correlation zero within its error
    iid = [SampleIncrements(64, columns={"dq": x[:2000], "deps22": x[2000:]})]
    c = lag_correlation(iid, "dq")
    assert abs(c.r) < 3 * c.sigma and c.n == 1999
    # a moving sum is lag-1 correlated (rank correlation of x_k + x_{k+1}: about 0.5)
    ma = x[:-1] + x[1:]
    c = lag_correlation([SampleIncrements(64, columns={"dq": ma})], "dq")
    assert 0.4 < c.r < 0.6 and c.p_value < 1e-10
    # lag 0 between columns: deps22 a monotone function of dq gives r = 1
    s = SampleIncrements(64, columns={"dq": x, "deps22": x ** 3})
    assert lag_correlation([s], "dq", "deps22", 0).r == pytest.approx(1.0, abs=1e-5)
    # pairs never straddle samples: two samples of 1 event give no pair
    one = [SampleIncrements(64, columns={"dq": [1.0]})] * 2
    assert lag_correlation(one, "dq").n == 0
    # i.i.d. within each size, scales 1000 times apart between sizes: no correlation (ranking
    # the pooled pairs of both sizes together would find r near 0.75)
    mixed = [SampleIncrements(n, columns={"dq": rng.exponential(scale, 50)})
             for n, scale in ((64, 1.0), (1024, 1e-3)) for _ in range(20)]
    c = lag_correlation(mixed, "dq")
    assert abs(c.r) < 3 * c.sigma and c.n == 40 * 49
    with pytest.raises(InputError, match="unknown increment column"):
        lag_correlation(iid, "nope")


def test_fixed_windows_equal_staircase_differences(toy, small_packing, tmp_path):
    # events every 0.004, steps of 0.01, windows of 0.02: several events per window
    fx = FixedIncrements(delta_q=0.02)
    _run(small_packing, tmp_path, [fx], spacing=0.004, dq=0.01, steps=10)
    (s,) = fx.results.samples
    w = windows(s, 0.02)
    assert len(w.delta_eps22) == 5
    # the staircase read at the window ends (every second step row) gives the same strains
    stair = s.steps_eps22[::2]
    assert np.allclose(w.delta_eps22, np.diff(stair), rtol=1e-12, atol=1e-16)
    # counts: events at q = 0.004 k fall in (0.02 j, 0.02 (j + 1)]
    q = s.q
    for j in range(5):
        inside = (q > 0.02 * j + 1e-12) & (q <= 0.02 * (j + 1) + 1e-12)
        assert w.C[j] == s.c[inside].sum()
    assert np.allclose(w.C_over_N, w.C / small_packing.n)
    # analyser results and HDF5 round trip
    pw = fx.results.windows[small_packing.n]
    assert np.array_equal(pw.delta_eps22, w.delta_eps22)
    dq, samples, back = read_fixed(fx.write(tmp_path / "fixed.h5"))
    assert dq == 0.02 and len(samples) == 1
    assert np.array_equal(back[small_packing.n].C, w.C)


def test_windows_refuse_bad_width_and_pool_by_size():
    s = SampleIncrements(100, columns={"q": [0.5, 1.5, 1.7], "deps22": [1.0, 2.0, 4.0],
                                       "c": [1, 2, 3]}, steps_q=[0, 1, 2])
    w = windows(s, 1.0)
    assert np.array_equal(w.delta_eps22, [1.0, 6.0]) and np.array_equal(w.C, [1, 5])
    assert len(pooled([s, s], 1.0)[100].C) == 4
    with pytest.raises(InputError, match="delta_q"):
        windows(s, 0.0)
    with pytest.raises(InputError, match="delta_q"):
        FixedIncrements(-1.0)


def _soft_copy(rigid, rng, elastic=1e-7):
    """The same rearrangements, each window with an elastic strain ~ ``elastic`` added."""
    noise = elastic * rng.lognormal(0.0, 0.3, len(rigid.C))
    return Windows(rigid.n, rigid.delta_q, rigid.delta_eps22 + noise, rigid.C, rigid.C_over_N)


def test_above_floor_sees_through_the_elastic_strain_of_soft_contacts():
    """Rigid windows: 70 % exactly 0 (nothing lost), the rest Pareto-tailed rearrangements.
    The soft copy (the same rearrangements plus an elastic strain of ~1e-7 in every
    window) differs over all windows (KS ~0.7) but not above its elastic floor; a soft
    side that rearranges twice as strongly is told apart there."""
    from scipy.stats import ks_2samp

    rng = np.random.default_rng(3)
    m = 4000
    c = np.where(rng.random(m) < 0.3, rng.integers(1, 20, m), 0)
    d = np.where(c > 0, 1e-5 * (1.0 + rng.pareto(0.6, m)), 0.0)
    rigid = Windows(1024, 1e-3, d, c, c / 1024)
    soft = _soft_copy(rigid, np.random.default_rng(4))
    assert ks_2samp(rigid.delta_eps22, soft.delta_eps22).statistic > 0.6
    same = above_floor(rigid, soft)
    assert same["floor"] == pytest.approx(1e-6, rel=0.1)  # 10 x the median elastic strain
    assert same["rigid_fraction"] == pytest.approx(same["soft_fraction"], abs=0.01)
    assert same["rigid_fraction"] == pytest.approx(np.mean(c > 0), abs=0.01)
    assert same["ks"] < 0.05 and same["p_value"] > 0.05
    stronger = Windows(1024, 1e-3, 2.0 * soft.delta_eps22, c, c / 1024)
    assert above_floor(rigid, stronger)["p_value"] < 1e-6
    with pytest.raises(InputError, match="no soft window without a lost contact"):
        above_floor(rigid, Windows(1024, 1e-3, soft.delta_eps22, c + 1, c / 1024))


def _md_like(seed, big):
    """An MD-like sample: one event per window of 1e-3, an elastic strain that drifts
    along q (its level set per sample), and the strain steps ``big`` (0: none) on top."""
    rng = np.random.default_rng(seed)
    m = len(big)
    q = (np.arange(m) + 1.0) * 1e-3
    elastic = 1e-7 * rng.uniform(1.0, 3.0) * (1.0 + q / 0.2)
    c = (big > 0).astype(int) * rng.integers(1, 10, m)
    return SampleIncrements(1024, columns={"q": q, "deps22": elastic + big, "c": c},
                            steps_q=np.concatenate([[0.0], q]))


def test_lag1_above_ignores_the_elastic_drift_and_finds_correlated_steps():
    """Successive elastic strains correlate (they drift together), independent strain
    steps above the floor do not: lag1_above sees only the latter. Steps that follow an
    AR(1) process in log (phi = 0.8) are found correlated."""
    from granular.analysis.increments import lag_correlation

    rng = np.random.default_rng(0)
    m = 400
    quiet = [_md_like(k, np.zeros(m)) for k in range(6)]
    assert lag_correlation(quiet, "deps22").r > 0.9  # the elastic drift alone
    indep = [_md_like(k, np.where(rng.random(m) < 0.5, 1e-5 * (1 + rng.pareto(0.6, m)), 0.0))
             for k in range(6)]
    r = lag1_above(indep, 1e-3, 1e-6)
    assert r.n > 200 and abs(r.r) < 3 * r.sigma
    assert lag1_above(quiet, 1e-3, 1e-6).n == 0  # nothing above the floor
    ar = []
    for k in range(6):
        z = np.zeros(m)
        for t in range(1, m):
            z[t] = 0.8 * z[t - 1] + rng.normal()
        ar.append(_md_like(10 + k, 1e-5 * np.exp(z)))
    r = lag1_above(ar, 1e-3, 1e-6)
    assert r.r > 0.6 and r.p_value < 1e-6


def test_foreign_files_are_refused(tmp_path):
    import h5py

    from granular.errors import FileFormatError

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["schema"] = "granular.eventlog"
    with pytest.raises(FileFormatError, match="not a granular increments file"):
        read_increments(tmp_path / "other.h5")
    with pytest.raises(FileFormatError, match="not a granular fixed_increments file"):
        read_fixed(tmp_path / "other.h5")


def test_zero_width_events_join_the_rearrangement_before_them():
    cols = {"q": [0.0, 0.1, 0.1, 0.1, 0.3], "dq": [0.0, 0.1, 0.0, 0.0, 0.2],
            "deps22": [1e-4, 2e-4, 1e-15, 0.0, 3e-4], "deps11": [-1e-4, -2e-4, 0, 0, -3e-4],
            "c": [1, 2, 8, 6, 1], "gained": [0, 1, 0, 0, 2], "iterations": [3, 4, 5, 6, 7]}
    s = SampleIncrements(64, "gqsm", 0, {k: np.asarray(v) for k, v in cols.items()})
    m, k = merge_zero_width(s)
    assert k == 2 and m.n_events == 3
    assert m.q.tolist() == [0.0, 0.1, 0.3] and m.dq.tolist() == [0.0, 0.1, 0.2]
    assert m.c.tolist() == [1, 16, 1] and m.iterations.tolist() == [3, 15, 7]
    for name in ("deps22", "deps11", "c", "gained", "iterations"):   # nothing lost
        assert m.columns[name].sum() == pytest.approx(s.columns[name].sum(), rel=1e-12)
    assert merge_zero_width(m)[1] == 0 and merge_zero_width(SampleIncrements(4))[1] == 0
