"""The Gymnasium environment: spaces, check_env, the stepping loop and its observers."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from toy_driver import Recorder

import granular
from granular import InputError
from granular.analysis import NotComputedError
from granular.env import ENV_ID, BiaxialEnv, register_env
from granular.events import Event, Observer


@pytest.fixture
def env(toy, small_packing):
    e = BiaxialEnv(small_packing, driver="toy", max_dq=0.05)
    yield e
    e.close()


def _driver_u(env):
    return env.driver.state().u


def test_check_env_passes(toy, small_packing):
    """Gymnasium's checker on the registered env; only its infinite-bound notes allowed."""
    env = gymnasium.make(ENV_ID, packing=small_packing, driver="toy")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert others == []
    env.close()


def test_spaces(env, toy, small_packing):
    assert env.action_space.shape == (1,)
    assert env.action_space.low[0] == 0.0 and env.action_space.high[0] == 0.05  # toy loads only
    unl = BiaxialEnv(small_packing, driver="toy-unload", max_dq=0.02)
    assert unl.action_space.low[0] == -0.02
    obs, info = env.reset(seed=0)
    assert set(obs) == {"q", "eps11", "eps22", "eps_v", "W", "n_contacts"}
    assert obs in env.observation_space
    assert obs["n_contacts"].dtype == np.int64 and obs["q"].dtype == np.float64
    assert float(obs["q"]) == 0.0 and float(obs["eps22"]) == 0.0
    assert info["events"] == [] and info["step"] == 0


def test_registration_is_idempotent(toy, small_packing):
    register_env()
    register_env()
    assert ENV_ID in gymnasium.registry
    env = gymnasium.make("granular.env:" + ENV_ID, packing=small_packing, driver="toy",
                         max_dq=0.01)
    assert isinstance(env.unwrapped, BiaxialEnv) and env.unwrapped.max_dq == 0.01
    env.close()


def test_import_granular_does_not_import_gymnasium():
    import subprocess
    import sys

    code = ("import sys, granular; assert 'gymnasium' not in sys.modules; "
            "granular.BiaxialEnv; assert 'gymnasium' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_strains_are_the_sum_of_event_increments(env):
    env.reset(seed=0)
    events = []
    q_obs = []
    for dq in (0.013, 0.0, 0.027, 0.004, 0.031, 0.025):
        obs, reward, terminated, truncated, info = env.step(np.array([dq]))
        assert terminated is False and truncated is False
        events += info["events"]
        q_obs.append(float(obs["q"]))
        # reward is the load energy released by the step's rearrangements
        assert reward == pytest.approx(-sum(e.dW for e in info["events"]), abs=1e-15)
        for name, key in (("deps11", "eps11"), ("deps22", "eps22"), ("deps_v", "eps_v")):
            assert float(obs[key]) == pytest.approx(sum(getattr(e, name) for e in events),
                                                    abs=1e-14)
        assert float(obs["W"]) == pytest.approx(sum(e.dW for e in events), abs=1e-14)
    assert len(events) == 10  # events every 0.01 up to q = 0.1
    assert [e.index for e in events] == list(range(10))
    q = np.array([e.q for e in events])
    assert np.all(np.diff(q) > 0) and np.all(np.array([e.dq for e in events]) > 0)
    assert np.allclose(np.cumsum([e.dq for e in events]), q)
    assert np.all(np.diff([e.step for e in events]) >= 0)
    assert q_obs == pytest.approx(np.cumsum([0.013, 0.0, 0.027, 0.004, 0.031, 0.025]))
    # the dW of each event follows the biaxial formula p d eps_v - q d eps22
    for e in events:
        assert e.dW == pytest.approx(1.0 * e.deps_v - e.q * e.deps22, rel=1e-12)
    # the iterated case is reported: c = 2 in some events
    assert {e.n_lost for e in events} == {1, 2}


def test_isotropic_loading_work(toy, small_packing):
    env = BiaxialEnv(small_packing, driver="toy", loading="isotropic", p=2.0)
    env.reset()
    _, reward, *_, info = env.step(0.02)
    for e in info["events"]:
        assert e.dW == pytest.approx((2.0 + e.q) * e.deps_v, rel=1e-12)
    assert reward == pytest.approx(-sum(e.dW for e in info["events"]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 0.0501, 1.0, -0.01, "0.01", True,
                                 [0.01, 0.01], np.zeros((1, 1)), 1j, None])
def test_bad_dq_raises_before_any_change(env, bad):
    rec = env.attach(Recorder())
    env.reset(seed=0)
    env.step(0.015)
    before = (env.q, env.step_index, env.n_events, _driver_u(env).copy(), len(rec.events),
              len(rec.records))
    with pytest.raises(InputError):
        env.step(bad)
    after = (env.q, env.step_index, env.n_events, _driver_u(env), len(rec.events),
             len(rec.records))
    assert before[:3] == after[:3] and before[4:] == after[4:]
    assert np.array_equal(before[3], after[3])
    env.step(0.01)  # still usable
    assert env.n_events == 2


def test_negative_dq_with_an_unloading_driver(toy, small_packing):
    env = BiaxialEnv(small_packing, driver="toy-unload", max_dq=0.05)
    env.reset()
    env.step(0.03)
    obs, *_ = env.step(-0.02)
    assert float(obs["q"]) == pytest.approx(0.01)


def test_action_forms(env):
    env.reset()
    for action in (0.01, np.float32(0.01), np.array(0.01), np.array([0.01]), 0):
        env.step(action)
    assert env.q == pytest.approx(0.04)


def test_step_before_reset_and_unknown_options(env):
    with pytest.raises(InputError, match="reset"):
        env.step(0.01)
    with pytest.raises(InputError, match="reset option"):
        env.reset(options={"bogus": 1})


def test_constructor_validation(toy, small_packing):
    with pytest.raises(InputError, match="unknown driver 'nope'; available: .*toy"):
        BiaxialEnv(small_packing, driver="nope")
    with pytest.raises(InputError, match="unknown loading path"):
        BiaxialEnv(small_packing, driver="toy", loading="nope")
    with pytest.raises(InputError, match="max_dq"):
        BiaxialEnv(small_packing, driver="toy", max_dq=-1)
    with pytest.raises(InputError, match="no option"):
        BiaxialEnv(small_packing, driver="toy", driver_options={"bogus": 1})
    with pytest.raises(InputError, match="Packing"):
        BiaxialEnv(np.zeros(3), driver="toy")
    # a class and an instance are accepted as well as a name
    assert BiaxialEnv(small_packing, driver=toy.ToyDriver).driver.name == "toy"
    drv = toy.ToyDriver(spacing=0.02)
    assert BiaxialEnv(small_packing, driver=drv).driver is drv


def test_same_seed_same_events(toy, small_packing):
    runs = []
    for _ in range(2):
        env = BiaxialEnv(small_packing, driver="toy")
        env.reset(seed=42)
        runs.append([e for _ in range(4) for e in env.step(0.02)[4]["events"]])
    assert runs[0] == runs[1] and len(runs[0]) == 8
    assert runs[0][0] != runs[0][1]


def test_reset_restarts_from_the_sample(env, small_packing):
    env.reset()
    env.step(0.05)
    assert not np.array_equal(env.packing.lengths, small_packing.lengths)
    obs, _ = env.reset()
    assert env.q == 0.0 and env.n_events == 0 and float(obs["eps22"]) == 0.0
    assert np.array_equal(env.packing.positions, small_packing.positions)
    assert np.array_equal(env.lengths0, small_packing.lengths)


def test_packing_property_is_the_current_state(env, small_packing):
    env.reset()
    env.step(0.035)
    pk = env.packing
    assert isinstance(pk, granular.Packing) and pk.n == small_packing.n
    assert np.array_equal(pk.dofs, env.driver.state().u)
    assert pk.metadata["q"] == pytest.approx(0.035)
    assert pk.metadata["seed"] == small_packing.metadata["seed"]


def test_reset_prepares_a_sample_from_np_random(toy, small_packing, monkeypatch):
    import sys

    preparation = sys.modules["granular.prepare"]  # the module (the package exports the function)

    seeds = []

    def fake_prepare(n, seed=0, p=1.0, **kw):
        seeds.append((n, seed, p))
        return small_packing

    monkeypatch.setattr(preparation, "prepare", fake_prepare)
    env = BiaxialEnv(None, driver="toy", n=36, p=1.5)
    env.reset(seed=7)
    env.reset()
    env.reset(seed=7)
    env.reset(seed=8)
    assert [s[0] for s in seeds] == [36] * 4 and {s[2] for s in seeds} == {1.5}
    assert seeds[0][1] == seeds[2][1] and seeds[0][1] != seeds[1][1] != seeds[3][1]
    with pytest.raises(InputError, match="sample"):
        env.reset(options={"checkpoint": {}})


def test_driver_failure_terminates(toy, small_packing):
    env = BiaxialEnv(small_packing, driver="toy", driver_options={"fail_at": 0.03})
    env.reset()
    _, _, terminated, truncated, info = env.step(0.025)
    assert not terminated and len(info["events"]) == 2
    _, _, terminated, truncated, info = env.step(0.025)
    assert terminated and not truncated and "toy failure" in info["failure"]
    assert info["events"] == []
    with pytest.raises(InputError, match="failed"):
        env.step(0.01)
    env.reset()
    assert env.step(0.01)[2] is False


def test_observers_share_one_snapshot_per_notification(env):
    a, b = Recorder(), Recorder()
    env.attach(a)
    env.attach(b)
    assert env.analysers == (a, b)
    env.reset()
    env.step(0.025)
    env.step(0.01)
    assert a.snapshots[0] is b.snapshots[0]
    assert all(x is y for x, y in zip(a.records, b.records, strict=True))
    assert all(x is y for x, y in zip(a.events, b.events, strict=True))
    assert a.records[0].snapshot is b.records[0].snapshot
    assert [r.step for r in a.records] == [1, 2]
    # the events of the records are the events notified one by one, in order
    assert [e for r in a.records for e in r.events] == a.events
    assert a.records[-1].n_events == len(a.events) == 3
    # shared arrays are read-only
    with pytest.raises(ValueError):
        a.snapshots[0].u[0] = 1.0
    with pytest.raises(ValueError):
        a.events[0].lost[0, 0] = 99


def test_attach_twice_is_refused(env, toy, small_packing):
    rec = env.attach(Recorder())
    with pytest.raises(InputError, match="already attached to this"):
        env.attach(rec)
    other = BiaxialEnv(small_packing, driver="toy")
    with pytest.raises(InputError, match="another"):
        other.attach(rec)
    env.detach(rec)
    other.attach(rec)
    with pytest.raises(InputError, match="not attached"):
        env.detach(rec)
    with pytest.raises(InputError, match="Observer"):
        env.attach(object())


def test_results_before_and_after_conclusion(env):
    rec = Recorder()
    with pytest.raises(NotComputedError, match="not concluded yet"):
        _ = rec.results.n_events
    assert not hasattr(rec.results, "dq")  # NotComputedError is an AttributeError
    env.attach(rec)
    env.reset()
    env.step(0.035)
    with pytest.raises(NotComputedError):
        _ = rec.results.dq
    env.close()
    assert rec.concluded and rec.results.n_events == 3 == rec.n_events
    assert np.allclose(rec.results.dq, 0.01)
    with pytest.raises(NotComputedError, match="known results: n_events, dq"):
        _ = rec.results.bogus
    env.close()  # a second close does not conclude twice
    assert rec.concluded_runs == 1


def test_late_attach_starts_from_the_current_state(env):
    env.reset()
    env.step(0.025)
    rec = env.attach(Recorder())
    assert rec.snapshots[0].step == 1 and rec.snapshots[0].n_events == 2
    env.step(0.01)
    assert [e.index for e in rec.events] == [2]


def test_event_before_reset_is_an_error():
    rec = Recorder()
    with pytest.raises(InputError, match="before any reset"):
        rec.on_event(None)


def test_plain_observer_gets_the_hooks(env):
    class Counting(Observer):
        def __init__(self):
            self.calls = []

        def on_reset(self, snapshot):
            self.calls.append("reset")

        def on_event(self, event):
            self.calls.append("event")

        def on_step(self, record):
            self.calls.append("step")

        def on_close(self):
            self.calls.append("close")

    c = env.attach(Counting())
    env.reset()
    env.step(0.015)
    env.detach(c)
    assert c.calls == ["reset", "event", "step", "close"]


def test_event_equality_and_fields():
    e = Event(index=0, step=1, q=0.1, dq=0.1, deps11=0.0, deps22=1e-4, deps_v=-1e-4, dW=-2e-4,
              lost=[[1, 2]], gained=np.zeros((0, 2)), iterations=3,
              diagnostics={"r": float("nan")})
    same = Event(index=0, step=1, q=0.1, dq=0.1, deps11=0.0, deps22=1e-4, deps_v=-1e-4,
                 dW=-2e-4, lost=np.array([[1, 2]]), gained=[], iterations=3,
                 diagnostics={"r": float("nan")})
    assert e == same and e.n_lost == 1 and e.n_gained == 0 and e.gained.shape == (0, 2)
    assert e.lost.dtype == np.int64
    assert e != Event(**{**e.__dict__, "lost": [[1, 3]]})
    with pytest.raises(TypeError):
        hash(e)


def test_run_to_steps_on_a_grid_of_q_and_reports_failure(toy, small_packing):
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05)
    env.reset()
    seen = []
    assert env.run_to(0.01, 0.003, lambda info: seen.append(env.q)) is None
    # steps end at k dq, the last one cut at q_max; a second call has nothing to do
    assert seen == pytest.approx([0.003, 0.006, 0.009, 0.01], abs=1e-15)
    assert env.step_index == 4 and env.q == 0.01
    assert env.run_to(0.01, 0.003) is None and env.step_index == 4
    with pytest.raises(InputError, match="dq must be a positive number"):
        env.run_to(0.02, 0.0)
    with pytest.raises(InputError, match="q_max must be a finite number >= 0"):
        env.run_to(float("nan"), 0.01)
    failing = BiaxialEnv(small_packing, driver="toy", driver_options={"fail_at": 0.03})
    failing.reset()
    assert "toy failure" in failing.run_to(0.1, 0.01)
    assert failing.step_index == 3  # it stopped with the step that failed
