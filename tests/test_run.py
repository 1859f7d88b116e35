"""The one run flow (granular.run): one set of resume checks, in the same words through
``granular run`` and an ensemble; compare on another loading path; the driver's counters."""

import numpy as np
import pytest
from samples import StopAtCall

from granular.cli import main
from granular.ensemble import SampleSpec, log_path, run_sample, sample_path
from granular.errors import InputError
from granular.io import read_eventlog
from granular.run import RunSettings, run_one

TOY = SampleSpec(36, 0, "toy", 0.1, 0.004)
CLI = {"--driver": "toy", "--q-max": "0.1", "--dq": "0.004"}


@pytest.fixture
def stopped(toy, small_packing, tmp_path):
    """An ensemble folder holding one toy run stopped part-way (a log, no status)."""
    out = tmp_path / "ensemble"
    sample_path(out, TOY).parent.mkdir(parents=True)
    small_packing.save(sample_path(out, TOY))
    assert run_sample(TOY, out, stop=StopAtCall(4))["status"] == "stopped"
    return out


def _cli_resume(out, **changes):
    args = {**CLI, **changes}
    return main(["run", str(sample_path(out, TOY)), *(x for kv in args.items() for x in kv),
                 "-o", str(log_path(out, TOY)), "--resume", "--quiet"])


@pytest.mark.parametrize(("spec_change", "cli_change", "words"), [
    ({"dq": 0.002}, {"--dq": "0.002"}, "was run with dq=0.004 but this run asks for dq=0.002"),
    ({"driver_options": {"spacing": 0.02}}, {"--option": "spacing=0.02"},
     "was run with option spacing=0.01 but this run asks for option spacing=0.02"),
])
def test_other_settings_on_resume_are_refused_in_the_same_words_by_run_and_ensemble(
        stopped, capsys, spec_change, cli_change, words):
    log = log_path(stopped, TOY)
    before = log.read_bytes()
    other = SampleSpec(**{**TOY.to_dict(), **spec_change})
    with pytest.raises(InputError) as refused:
        run_sample(other, stopped)
    assert words in str(refused.value)
    assert _cli_resume(stopped, **cli_change) == 2
    assert capsys.readouterr().err.strip() == f"granular: error: {refused.value}"
    assert log.read_bytes() == before  # refused before anything was written
    # with the same settings, either one resumes it; the ensemble finishes it
    done = run_sample(TOY, stopped)
    assert done["status"] == "done" and done["resumed"]
    assert read_eventlog(log).steps["q"][-1] == pytest.approx(0.1)


def test_the_cli_extends_a_run_but_an_ensemble_keeps_its_q_max(stopped, capsys):
    longer = SampleSpec(**{**TOY.to_dict(), "q_max": 0.12})
    with pytest.raises(InputError, match="was run with q_max=0.1 but this run asks for "
                                         "q_max=0.12"):
        run_sample(longer, stopped)
    assert _cli_resume(stopped, **{"--q-max": "0.12"}) == 0
    assert read_eventlog(log_path(stopped, TOY)).steps["q"][-1] == pytest.approx(0.12)


def test_a_resumed_run_writes_the_log_of_an_uninterrupted_one(toy, small_packing, tmp_path):
    from samples import assert_same_contents, h5_contents

    settings = RunSettings("toy", {}, "biaxial", None, 0.1, 0.004)
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    whole = run_one(small_packing, settings, full)
    assert not whole.resumed and whole.failure is None and not whole.stopped
    stopped = run_one(small_packing, settings, part, stop=StopAtCall(7))
    assert stopped.stopped and 0 < stopped.env.step_index < whole.env.step_index
    with pytest.raises(InputError, match="exists; use --resume"):
        run_one(small_packing, settings, part)
    resumed = run_one(small_packing, settings, part, resume="yes")
    assert resumed.resumed and resumed.env.n_events == whole.env.n_events
    assert_same_contents(h5_contents(full), h5_contents(part))
    moved = small_packing.with_dofs(small_packing.dofs * 1.01)
    with pytest.raises(InputError, match="was started from another sample"):
        run_one(moved, settings, part, resume="yes")


def test_compare_follows_another_loading_path(tmp_path):
    """Under isotropic loading the forces of a rigid isostatic packing grow as p + q: no
    contact opens, so GQSM shows no event and no strain at any increment, where the
    biaxial path of the same sample rearranges by q = 0.011."""
    from granular.compare import compare_drivers, run_increments
    from granular.prepare import prepare

    packing = prepare(64, seed=1)
    iso = run_increments("gqsm", [packing], q_max=0.02, dq=1e-3, loading="isotropic")
    assert iso.failures == [] and len(iso.deps22) == 20
    assert all(d == 0.0 for d in iso.deps22) and all(c == 0.0 for c in iso.c_over_n)
    bi = run_increments("gqsm", [packing], q_max=0.02, dq=1e-3)
    assert max(bi.c_over_n) > 0 and sum(bi.deps22) > 0  # compressed along 2
    stairs = compare_drivers([packing], q_max=0.02, dq=1e-3, drivers=("gqsm",),
                             out_dir=tmp_path, loading="isotropic").records["gqsm"]
    assert stairs.q == [] and len(stairs.staircase) == 21
    assert all(eps == 0.0 for _, eps in stairs.staircase)


def test_every_driver_reports_its_progress_counters(toy, small_packing):
    """The toy counts no moves; GQSM's count is the sum of its events' iterations."""
    from granular.analysis.increments import Increments
    from granular.drivers import Progress
    from granular.env import BiaxialEnv

    env = BiaxialEnv(small_packing, driver="toy")
    env.reset()
    env.run_to(0.05, 0.01)
    assert env.driver.progress() == Progress(q=pytest.approx(0.05), moves=None, cascade=0)
    inc = Increments()
    env = BiaxialEnv(small_packing, driver="gqsm", analysers=[inc])
    env.reset()
    env.run_to(0.2, 0.01)
    env.close()
    counters = env.driver.progress()
    assert counters.q == pytest.approx(0.2) and counters.cascade == 0
    assert inc.samples[0].n_events > 0
    assert counters.moves == int(np.sum(inc.samples[0].columns["iterations"]))
