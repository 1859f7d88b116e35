"""The adaptive choice of the MD batches' kernel (granular.kernels.md.policy), as a pure
object: timings are fed in, its choices and give-up budgets checked. No Taichi, no clock.

A simulated machine gives each kernel a cost in seconds per step; a team launch leaves
early where the kernel would, at the first step whose spins exceed the policy's budget,
with the spins of a thread that worked k c_s / P and waited the rest of the launch.
"""

import math

import pytest

from granular.kernels.md.policy import (
    TEAM_MIN_STEPS,
    TEAM_PROBE_RATIO,
    TEAM_PROBE_RATIO_MAX,
    TEAM_SETTLE,
    TEAM_SLACK_SECONDS,
    TEAM_TIMINGS,
    TeamLaunch,
    _TeamPolicy,
    give_up_budget,
)

SPIN = 1e-8     # seconds per spin of the simulated CPU
THREADS = 2
FAST = 1.3e-4   # s per step of a team on free cores, against 2e-4 for the serial kernel


def team_launch(pol: _TeamPolicy, asked: int, team_cost: float) -> "tuple[int, float]":
    """(steps done, seconds) of a team launch of ``asked`` steps at ``team_cost`` s/step.

    After k steps the launch has taken k team_cost; thread 0 worked k c_s / P of it and
    spun the rest, (k team_cost - k c_s / P) / SPIN spins. The kernel leaves after the
    first step where they exceed slack + budget k (never without a budget).
    """
    budget, slack = pol.budget(SPIN, THREADS)
    if budget == 0:
        return asked, asked * team_cost
    serial = pol.cost(False)
    lost_per_step = team_cost - serial / THREADS       # seconds spun per step
    excess = lost_per_step / SPIN - budget              # spins per step over the budget
    done = asked if excess <= 0 else min(asked, math.floor(slack / excess) + 1)
    return done, done * team_cost


def drive(pol: _TeamPolicy, launches: int, batch: int, team_cost: float,
          serial_cost: float) -> "list[TeamLaunch]":
    """``launches`` launches of ``batch``-step batches (a batch goes on where a launch
    left it) on the simulated machine; returns the launches as the policy recorded them."""
    left = batch
    for _ in range(launches):
        team, steps = pol.choose(left)
        if team:
            done, seconds = team_launch(pol, steps, team_cost)
        else:
            done, seconds = steps, steps * serial_cost
        pol.record(team, steps, done, seconds)
        left = left - done if left > done else batch
    return list(pol.history)[-launches:]


def work(launches: "list[TeamLaunch]", team: bool) -> int:
    """Steps the ``team`` (or one-thread) kernel did in ``launches``."""
    return sum(r.done for r in launches if r.team == team)


def test_give_up_budget_is_the_break_even_against_the_serial_kernel():
    """A thread that worked k c_s / P and spun max S_t = k b + a spins has taken exactly
    k c_s + sigma: the team has lost sigma against the serial kernel."""
    c_s, sigma = 2e-4, 0.02
    for threads in (2, 3, 4):
        b, a = give_up_budget(c_s, SPIN, threads, sigma)
        assert a == round(sigma / SPIN)
        for k in (1, 200, 20_000):
            elapsed = k * c_s / threads + (k * b + a) * SPIN
            assert elapsed == pytest.approx(k * c_s + sigma, rel=1e-4)
    assert give_up_budget(1e-12, 1.0, 2, 1e-12) == (1, 1)     # never a zero budget


def test_settling_times_the_serial_kernel_first_and_budgets_only_then():
    fixed = _TeamPolicy(adaptive=False)
    assert fixed.choose(1) == (True, 1) and fixed.choose(10**6) == (True, 10**6)
    assert fixed.budget(SPIN, THREADS) == (0, 0)        # explicit threads never leave
    pol = _TeamPolicy(adaptive=True)
    assert pol.choose(TEAM_MIN_STEPS - 1) == (False, TEAM_MIN_STEPS - 1)  # short: one thread
    assert pol.budget(SPIN, THREADS) == (0, 0)          # no serial timing yet
    launches = drive(pol, 6, 100 * TEAM_MIN_STEPS, team_cost=FAST, serial_cost=3e-4)
    # each kernel compiled (its first launch), then timed twice, in turn, on short launches
    assert [(r.team, r.asked) for r in launches] == [
        (False, TEAM_MIN_STEPS), (False, TEAM_MIN_STEPS), (True, TEAM_MIN_STEPS),
        (True, TEAM_MIN_STEPS), (False, TEAM_MIN_STEPS), (True, TEAM_MIN_STEPS)]
    assert [r.chosen for r in launches] == [None] * 5 + [True]
    assert len(pol.timings[True]) == len(pol.timings[False]) == TEAM_SETTLE
    assert pol.budget(SPIN, THREADS) == give_up_budget(3e-4, SPIN, THREADS)


def test_a_faster_team_is_chosen_and_kept_and_probes_get_rarer():
    pol = _TeamPolicy(adaptive=True)
    big = 100 * TEAM_MIN_STEPS
    rest = drive(pol, 400, big, team_cost=FAST, serial_cost=2e-4)[6:]
    assert all(r.done == r.asked for r in rest)   # a faster team never leaves, though it spins
    serial_time = 2e-4 * work(rest, False)
    total_time = FAST * work(rest, True) + serial_time
    assert work(rest, True) > 0.9 * (work(rest, True) + work(rest, False))
    assert 0 < serial_time <= 1.5 * total_time / TEAM_PROBE_RATIO   # probes cost ~1/ratio
    assert pol.ratio == TEAM_PROBE_RATIO_MAX   # confirmed again and again: probes get rarer
    tail = rest[-100:]
    assert 2e-4 * work(tail, False) <= 1.5 * FAST * work(tail, True) / TEAM_PROBE_RATIO_MAX


def test_one_team_launch_held_up_by_a_stalled_core_does_not_change_the_choice():
    """A stall longer than the slack ends a launch early: one slow timing of the team,
    outvoted by the median of its last TEAM_TIMINGS."""
    pol = _TeamPolicy(adaptive=True)
    drive(pol, 50, 100 * TEAM_MIN_STEPS, team_cost=FAST, serial_cost=2e-4)
    assert pol.best() is True
    stalled = 3 * TEAM_SLACK_SECONDS          # 30 steps done, then the other core stalled
    pol.record(True, 10_000, 30, 30 * FAST + stalled)
    assert pol.best() is True
    after = drive(pol, 20, 100 * TEAM_MIN_STEPS, team_cost=FAST, serial_cost=2e-4)
    assert work(after, True) > 0.9 * (work(after, True) + work(after, False))


@pytest.mark.parametrize("slower", [1.6, 30.0])
def test_a_team_that_gives_up_is_dropped_within_two_launches(slower):
    """The cores fill: every team launch now loses and leaves once it is TEAM_SLACK
    behind; the policy is back on the serial kernel after at most two such launches,
    each of which cost at most TEAM_SLACK more than the serial kernel would have."""
    pol = _TeamPolicy(adaptive=True)
    drive(pol, 50, 100 * TEAM_MIN_STEPS, team_cost=FAST, serial_cost=2e-4)
    assert pol.best() is True
    later = drive(pol, 300, 100 * TEAM_MIN_STEPS, team_cost=slower * 2e-4,
                  serial_cost=2e-4)
    first = next(k for k, r in enumerate(later) if r.chosen is False)
    assert sum(r.team for r in later[:first + 1]) <= 2
    for r in later:
        if r.team:
            assert r.seconds <= 2e-4 * r.done + TEAM_SLACK_SECONDS + slower * 2e-4
            assert r.done < r.asked or r.seconds < 2e-4 * r.done + TEAM_SLACK_SECONDS
    tail = later[-100:]
    assert work(tail, False) > 0.9 * (work(tail, True) + work(tail, False))
    lost = sum(r.seconds - 2e-4 * r.done for r in later if r.team)
    spent = sum(r.seconds for r in later)
    assert lost <= spent / TEAM_PROBE_RATIO         # probing a busy machine is cheap
    assert pol.ratio > TEAM_PROBE_RATIO             # ... and gets rarer


def test_a_machine_that_frees_up_is_followed():
    """Busy, the serial kernel is kept; once the cores free up, the next probe of the
    team finds it faster and the policy switches within TEAM_TIMINGS probes."""
    pol = _TeamPolicy(adaptive=True)
    drive(pol, 300, 100 * TEAM_MIN_STEPS, team_cost=6e-4, serial_cost=2e-4)
    assert pol.best() is False
    freed = drive(pol, 300, 100 * TEAM_MIN_STEPS, team_cost=FAST, serial_cost=2e-4)
    first = next(k for k, r in enumerate(freed) if r.chosen is True)
    assert sum(r.team for r in freed[:first + 1]) <= TEAM_TIMINGS - 1
    waited = sum(r.seconds for r in freed[:first + 1])
    # two waits between probes, each at most TEAM_PROBE_RATIO_MAX times a probe, which is
    # at most TEAM_SLACK behind the serial kernel
    probe = TEAM_SLACK_SECONDS + TEAM_MIN_STEPS * 2e-4
    assert waited <= 2 * (TEAM_PROBE_RATIO_MAX + 1) * probe
    tail = freed[-100:]
    assert work(tail, True) > 0.9 * (work(tail, True) + work(tail, False))


def test_the_history_holds_every_launch_as_recorded():
    pol = _TeamPolicy(adaptive=True)
    pol.record(False, 300, 300, 0.3)
    pol.record(True, 200, 17, 0.5)
    assert list(pol.history) == [TeamLaunch(False, 300, 300, 0.3, None),
                                 TeamLaunch(True, 200, 17, 0.5, None)]
