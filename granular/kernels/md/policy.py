"""The size of the CPU team of the MD batches and the adaptive choice of its kernel.

Host side only (no Taichi kernel): :func:`team_size` is the default thread count, and
:class:`_TeamPolicy` decides per launch between the team kernel and the one-thread
kernel (:mod:`granular.kernels.md.team`). The bits are the same whichever runs.
"""

import os
import statistics
from collections import deque
from typing import NamedTuple

from granular.kernels import ensure_init

#: Discs per thread below which MD batches keep to one thread by default: the team
#: kernel's two barriers per step cost ~1-2 us, a step ~10 ns per disc and thread.
TEAM_MIN_DISCS = 2048
#: Most threads a default team uses (teams were measured with 2 threads only; larger
#: ones, asked for explicitly, follow the same scheme).
TEAM_MAX_THREADS = 2
#: Default (adaptive) teams: batches shorter than this run on one thread; each kernel is
#: timed on launches of this many steps (:class:`_TeamPolicy`).
TEAM_MIN_STEPS = 200
#: The slower kernel is timed again once the faster one has worked this many times as
#: long as that timing took (probing costs at most 1/20 of the time) ...
TEAM_PROBE_RATIO = 20
#: ... and twice as many after each probe that confirms the choice, up to this ratio
#: (back to TEAM_PROBE_RATIO when a probe changes it).
TEAM_PROBE_RATIO_MAX = 320
#: Timings of each kernel before the policy settles; a kernel's cost is the median of
#: its last TEAM_TIMINGS timings, so that one slow launch (a thread woken late, the
#: machine's other work) does not decide.
TEAM_SETTLE = 2
TEAM_TIMINGS = 3
#: Longest launch of the chosen kernel (so that a long batch is probed as it runs).
TEAM_MAX_LAUNCH = 20_000

#: An adaptive team leaves its launch once it has taken this many seconds longer than the
#: serial kernel would have for the steps it did (a stall of a core up to about this long
#: is ridden out; a probe of the team on a busy machine costs at most about this much).
TEAM_SLACK_SECONDS = 0.02
#: Launches :attr:`_TeamPolicy.history` keeps (the latest), for traces.
TEAM_HISTORY = 10_000


class TeamLaunch(NamedTuple):
    """One launch of the default engine's batch loop, as the policy recorded it."""

    team: bool        # the team kernel ran (False: the one-thread kernel)
    asked: int        # steps the launch was given
    done: int         # steps it took (fewer: the team left early)
    seconds: float    # wall time of the launch
    chosen: "bool | None"   # the choice after it (True: the team; None: still settling)


def give_up_budget(serial_cost: float, spin_seconds: float, threads: int,
                   slack: float = TEAM_SLACK_SECONDS) -> "tuple[int, int]":
    """Spins (per step, fixed) after which a team of ``threads`` leaves its launch.

    Thread t of the team has worked about W / P (P threads, W the serial kernel's time
    ``serial_cost`` c_s per step times k steps) and spun S_t spins of ``spin_seconds``
    t_s each, so the launch has taken T_k >= k c_s / P + S_t t_s (s). It has lost
    against the serial kernel by more than ``slack`` sigma (s) once T_k > k c_s + sigma,
    i.e. once max_t S_t > k b + a with

        b = c_s (1 - 1/P) / t_s   (spins per step),   a = sigma / t_s   (spins).

    Returns (b, a), each at least 1.
    """
    b = serial_cost * (1.0 - 1.0 / max(threads, 2)) / spin_seconds
    return max(1, round(b)), max(1, round(slack / spin_seconds))


def _cpu_threads() -> int:
    """Threads a team can have: Taichi's ``cpu_max_num_threads``, at most the CPU count.

    Taichi 1.7's thread pool has no more workers than logical CPUs, whatever
    ``cpu_max_num_threads`` says; a bigger team would never gather.
    """
    from taichi.lang import impl

    return max(1, min(int(impl.current_cfg().cpu_max_num_threads), os.cpu_count() or 1))


def team_size(n: int) -> int:
    """Default threads of the MD batches for N discs on the CPU (1: the serial kernel).

    min(Taichi's CPU threads, TEAM_MAX_THREADS, N // TEAM_MIN_DISCS), at least 1.
    """
    ensure_init()
    return max(1, min(_cpu_threads(), TEAM_MAX_THREADS, int(n) // TEAM_MIN_DISCS))


class _TeamPolicy:
    """Per MD launch, the team kernel or the one-thread kernel, and how many steps.

    With explicit ``threads`` (``adaptive=False``) always the team, for the whole batch.
    Otherwise batches of fewer than TEAM_MIN_STEPS steps run on one thread. Longer ones
    first time each kernel, in turn, the serial kernel first, TEAM_SETTLE times on
    launches of TEAM_MIN_STEPS steps (each kernel's first launch, which compiles it, is
    not counted), then run on the one whose cost, the median seconds per step of its
    last TEAM_TIMINGS timings, is lower (the team on a tie). The other kernel is timed
    again on one launch of TEAM_MIN_STEPS steps once the work done since its last timing
    exceeds ``ratio`` times what that timing took: ``ratio`` starts at TEAM_PROBE_RATIO,
    doubles after each probe that leaves the choice as it was, up to
    TEAM_PROBE_RATIO_MAX, and starts again when a probe changes it. So probing costs at
    most 1 / TEAM_PROBE_RATIO of the time, far less on a machine that stays the same,
    and the choice follows the machine within seconds when its cores fill or free up.
    Launches of the chosen kernel are at most TEAM_MAX_LAUNCH steps long, so that a long
    batch is probed too.

    A team launch leaves early once it has taken TEAM_SLACK_SECONDS longer than the
    serial kernel would have for the steps it did (:meth:`budget`, counted in the
    barriers' spins, :func:`give_up_budget`): a core that stalls for a few milliseconds
    on an idle machine does not end it, and a probe of the team on a busy machine costs
    at most about TEAM_SLACK_SECONDS more than the serial kernel. Such a launch is timed
    like any other, by the steps it did: it is one slow timing of the team, which the
    median of three outvotes unless it happens again.
    Host side only: the bits are the same whichever kernel runs.
    """

    def __init__(self, adaptive: bool):
        self.adaptive = adaptive
        self.timings: dict[bool, list[float]] = {True: [], False: []}  # s per step
        self.launches = {True: 0, False: 0}
        self.ratio = TEAM_PROBE_RATIO
        self.work_since_probe = 0.0  # seconds on the chosen kernel since the last probe
        self.probe_seconds = 0.0     # what the last probe took
        self.history: deque[TeamLaunch] = deque(maxlen=TEAM_HISTORY)

    def cost(self, team: bool) -> "float | None":
        """Seconds per step of a kernel: the median of its last TEAM_TIMINGS timings."""
        t = self.timings[team]
        return statistics.median(t[-TEAM_TIMINGS:]) if t else None

    def best(self) -> "bool | None":
        """The kernel chosen now (True: the team), None before both are timed enough."""
        if min(len(t) for t in self.timings.values()) < TEAM_SETTLE:
            return None
        return self.cost(True) <= self.cost(False)

    def budget(self, spin_seconds: float, threads: int) -> "tuple[int, int]":
        """(spins per step, slack spins) after which a team launch leaves
        (:func:`give_up_budget` on the serial kernel's cost); (0, 0): never (explicit
        ``threads``, or no timing of the serial kernel yet)."""
        serial = self.cost(False)
        if not self.adaptive or serial is None:
            return 0, 0
        return give_up_budget(serial, spin_seconds, threads)

    def choose(self, nsteps: int) -> tuple[bool, int]:
        """(team kernel?, steps of this launch) for a batch of ``nsteps`` steps left."""
        if not self.adaptive:
            return True, nsteps
        if nsteps < TEAM_MIN_STEPS:
            return False, nsteps
        best = self.best()
        if best is None:   # settling: the kernel with fewer timings, the serial one first
            team = len(self.timings[True]) < len(self.timings[False])
            return team, TEAM_MIN_STEPS
        if self.work_since_probe >= self.ratio * self.probe_seconds:
            return not best, TEAM_MIN_STEPS
        return best, min(nsteps, TEAM_MAX_LAUNCH)

    def record(self, team: bool, asked: int, done: int, seconds: float) -> None:
        """Time of a launch of the ``team`` (or one-thread) kernel given ``asked`` steps
        that took ``done`` steps in ``seconds`` (a team that left early counts too, by
        the steps it did)."""
        self.launches[team] += 1
        if self.launches[team] > 1 and self.adaptive:
            self._timed(team, seconds / max(done, 1), seconds)
        self.history.append(TeamLaunch(team, asked, done, seconds, self.best()))

    def _timed(self, team: bool, per_step: float, seconds: float) -> None:
        """Add a timing; count the work on the chosen kernel or start a new probe period."""
        before = self.best()
        self.timings[team] = (self.timings[team] + [per_step])[-TEAM_TIMINGS:]
        if before == team:
            self.work_since_probe += seconds
            return
        self.work_since_probe, self.probe_seconds = 0.0, seconds   # a probe, or settling
        if before is not None:
            same = self.best() == before
            self.ratio = min(2 * self.ratio, TEAM_PROBE_RATIO_MAX) if same else TEAM_PROBE_RATIO
