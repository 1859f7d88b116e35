"""The team kernel of the MD engine: one launch per batch on several CPU threads.

The outer loop of :meth:`TeamKernels._advance_team` has one task per thread (a
_TEAM_SPLIT-iteration split each, so that Taichi hands each to its own worker); thread t
owns the discs of block t, [t N/T, (t+1) N/T), and the threads meet at spin barriers
twice per step (see :mod:`granular.kernels.md`). The forces sum the same terms in the
same order as the serial kernel, so the bits are the same for any thread count. Which
kernel runs a launch, and for how many steps, is :mod:`granular.kernels.md.policy`'s
choice (:meth:`TeamKernels._advance_team_batch`).
"""

import time

import numpy as np
import taichi as ti

from granular.kernels import epoch
from granular.kernels.md.parameters import (
    _CELL_SMALL,
    _HALF_SKIN,
    _MOVE2,
    _NONFINITE,
    _OVERFLOW,
    _RUNNING,
)

# Iterations per task of the outer loop (Taichi's CPU block size for a loop this short,
# so that each task, one thread of the team, is a separate split); spins thread 0 waits
# for the others before it leaves the batch to the one-thread kernel; what thread 0 adds
# to the arrival count to close it.
_TEAM_SPLIT = 512
_TEAM_WAIT = 2_000_000
_TEAM_CLOSED = 1 << 20
# Spins of each timing of the barrier's loop, timings taken (the fastest counts), and
# the result of this Taichi epoch.
_SPIN_COUNT = 100_000
_SPIN_REPEATS = 5
_spin_cache = {"epoch": -1, "seconds": 0.0}


@ti.kernel
def _spin(bar: ti.types.ndarray(dtype=ti.i64, ndim=1), count: ti.i64) -> ti.i64:
    """``count`` turns of the barrier's wait loop (an atomic max on a counter that never
    reaches its target, in a parallel loop of one task, so that the atomic stays one) on
    one thread; returns the spins."""
    spins = ti.cast(0, ti.i64)
    for _ in range(1):
        n = ti.cast(0, ti.i64)
        seen = ti.atomic_max(bar[0], -1)
        while seen < 1 and n < count:
            seen = ti.atomic_max(bar[0], -1)
            n += 1
        spins += n
    return spins


def spin_seconds() -> float:
    """Seconds of one turn of a barrier's wait loop on this CPU (measured once per
    Taichi initialisation: the fastest of _SPIN_REPEATS timings of _SPIN_COUNT spins
    on one thread, as a thread spins while the one it waits for is held up)."""
    if _spin_cache["epoch"] != epoch():
        bar = np.zeros(1, dtype=np.int64)
        _spin(bar, 1)   # compiles
        best = float("inf")
        for _ in range(_SPIN_REPEATS):
            t0 = time.perf_counter()
            spins = _spin(bar, _SPIN_COUNT)
            best = min(best, (time.perf_counter() - t0) / max(int(spins), 1))
        _spin_cache.update(epoch=epoch(), seconds=best)
    return float(_spin_cache["seconds"])


class TeamKernels:
    """The team kernel and its host loop, on the fields of
    :class:`granular.kernels.md.fields.MDFields` (``_team`` threads, compile-time)."""

    def _advance_team_batch(self, nsteps: int) -> int:
        """Up to ``nsteps`` MD steps with the team kernel or the one-thread kernel.

        The choice is :class:`~granular.kernels.md.policy._TeamPolicy`'s; the bits are the
        same either way. A team launch whose threads do not all turn up takes no step,
        and the batch then runs on one thread. The give-up budget in spins is the
        policy's (:meth:`~granular.kernels.md.policy._TeamPolicy.budget`), from the
        serial kernel's cost and :func:`spin_seconds`.
        """
        team, nsteps = self._policy.choose(nsteps)
        t0 = time.perf_counter()
        done = -1
        if team:
            self.bar[None] = 0
            self.sync.fill(0)
            self.team_done[None] = -1
            budget, slack = 0, 0   # never give up (explicit threads)
            if self._policy.adaptive:
                budget, slack = self._policy.budget(spin_seconds(), self._team)
            self._advance_team(self._nbr, nsteps, self._dt, budget, slack)
            done = int(self.team_done[None])
            if done < 0:
                self._team_fallbacks += 1
            elif done < nsteps and int(self.halt[None]) == _RUNNING:
                self._team_gave_up += 1
        if done < 0:
            done = int(self._advance_serial(self._nbr, nsteps, 0, self._dt, 0.0, 0.0))
        self._policy.record(team, nsteps, done, time.perf_counter() - t0)
        return done

    @ti.func
    def _barrier(self, b: ti.i64) -> ti.i64:
        """Spin until every thread of the team has reached barrier number b (1, 2, ...).

        bar counts arrivals; seq_cst atomics order every plain load and store around
        them, and all threads pass the same barriers in the same order. Returns the
        spins it waited.
        """
        ti.atomic_add(self.bar[None], 1)
        target = b * self._team
        seen = ti.atomic_max(self.bar[None], -1)
        spins = ti.cast(0, ti.i64)
        while seen < target:
            seen = ti.atomic_max(self.bar[None], -1)
            spins += 1
        return spins

    @ti.func
    def _team_forces(self, nbr: ti.template(), t: ti.i32, lo: ti.i32, hi: ti.i32):
        """Forces on discs lo <= i < hi (block t) into f, wf; max |F|^2 into tfm[t].

        Gives the bits of ``ContactForces._forces_half``: F_i sums its terms in ascending j, those
        of j < lo (the lower-cross entries, gathered first into facc[i]: no other thread
        writes facc[i]), then j in [lo, i) (pushed onto facc[i] in ascending j), then
        j > i (its own list; only j < hi are pushed, the next blocks gather theirs).
        """
        zeta = self.zeta[None]
        box = self.L[None]
        wv = self.V[None]
        for i in range(lo, hi):
            nl = self.nbr_lo[i]
            if nl > 0:
                fi, wi = self._pair_sum(nbr, i, 0, nl, self.x[i], self.v[i], self.rad[i],
                                        self.mass[i], zeta, self.facc[i], self.wacc[i],
                                        box, hi, False)
                self.facc[i] = fi
                if ti.static(self._periodic):
                    self.wacc[i] = wi
        fm = 0.0
        for i in range(lo, hi):
            fi, wfi = self._gathered_force(nbr, i, zeta, box, wv, hi)
            self.f[i] = fi
            self.wf[i] = wfi
            fm = ti.max(fm, fi.dot(fi))
        self.tfm[t] = fm

    @ti.func
    def _team_kick(self, t: ti.i32, lo: ti.i32, hi: ti.i32, dt: ti.f64, more: ti.i32, box):
        """Second half kick of block t and, if ``more``, the next step's kick and drift
        (``box``: the drift lengths of this step, read before thread 0 moves them)."""
        thr = self.par[_MOVE2]
        flag = 0
        for i in range(lo, hi):
            fi = self.f[i]
            vi = self.v[i] + 0.5 * dt * self.minv[i] * fi
            if more:
                vi, fl = self._kick_drift_disc(i, dt, vi, fi, thr, box)
                flag = ti.max(flag, fl)
            self.v[i] = vi
        self.tflag[t] = flag

    @ti.func
    def _team_walls(self, dt: ti.f64, more: ti.i32):
        """Thread 0 after the forces: F^c, max |F|^2, the walls' kick (and next drift)."""
        self._wall_sums(self.wf, self.Fc)
        fm = 0.0
        for u in range(self._team):
            fm = ti.max(fm, self.tfm[u])
        self.fmax2[None] = fm
        self._wall_kick(dt)
        self.nsteps[None] += 1
        self.pending[None] = 0
        if more:
            self.pending[None] = 1
            self._wall_kick_drift(dt)

    @ti.func
    def _team_steps(self, nbr: ti.template(), t: ti.i32, nsteps: ti.i32, dt: ti.f64,
                    pend: ti.i32, need0: ti.i32, box0, budget: ti.i64, slack: ti.i64):
        """The MD steps of thread t of the team (see :mod:`granular.kernels.md`).

        Per step: every thread takes the same rebuild decision from the flags of all; a
        rebuild is the cell sort (thread 0), a barrier, the lists of each block and a
        barrier (an overflow stops every thread there, the step pending); then the
        forces of each block, a barrier, thread 0 sums the walls and moves them while
        every thread kicks and drifts its block, and a barrier. ``pend``, ``need0``:
        pending and need as the batch started, ``box0`` the drift lengths then. With
        ``budget`` > 0 the team gives up after the step where the spins of the thread that
        spun most (as of the last barriers) exceed ``slack + budget * steps``
        (:func:`~granular.kernels.md.policy.give_up_budget`): the batch ends there, the
        state complete, and the host goes on as the policy chooses.
        """
        lo = self._block(t)
        hi = self._block(t + 1)
        thr = self.par[_MOVE2]
        b = ti.cast(0, ti.i64)
        need_host = need0
        flag0 = 0
        if pend == 0:           # the first step's kick and drift
            for i in range(lo, hi):
                vi, fl = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr, box0)
                self.v[i] = vi
                flag0 = ti.max(flag0, fl)
            if t == 0:
                self.pending[None] = 1
                self._wall_kick_drift(dt)
        self.tflag[t] = flag0
        b += 1
        spins = self._barrier(b)
        done = 0
        for k in range(nsteps):
            box = self._drift_box()   # thread 0 moves it only between the next barriers
            flag = 0
            for u in range(self._team):
                flag = ti.max(flag, self.tflag[u])
            need = need_host
            if flag >= 1:
                need = 1
            dl = ti.abs(self.L[None] - self.L_ref[None])
            if not ti.max(dl[0], dl[1]) <= self.par[_HALF_SKIN]:
                need = 1
                if not ti.max(dl[0], dl[1]) < 1e300:
                    flag = 2
            if flag == 2:
                if t == 0:
                    self.halt[None] = _NONFINITE
                break
            if need:
                if t == 0:
                    self._cells(1)
                b += 1
                spins += self._barrier(b)
                self._lists(nbr, 1, lo, hi)
                b += 1
                spins += self._barrier(b)
                if self.halt[None] == _OVERFLOW or self.halt[None] == _CELL_SMALL:
                    break
                if t == 0:
                    self._wall_lists(1)
                need_host = 0
            self._team_forces(nbr, t, lo, hi)
            self.tspin[t] = spins
            b += 1
            spins += self._barrier(b)
            more = 0
            if k + 1 < nsteps:
                more = 1
            if budget > 0:
                most = ti.cast(0, ti.i64)
                for u in range(self._team):
                    most = ti.max(most, self.tspin[u])
                if most > slack + budget * (k + 1):
                    more = 0
            if t == 0:
                self._team_walls(dt, more)
            self._team_kick(t, lo, hi, dt, more, box)
            done += 1
            if not more:
                break
            b += 1
            spins += self._barrier(b)
        if t == 0:
            self.need[None] = need_host
            self.team_done[None] = done

    @ti.func
    def _team_body(self, nbr: ti.template(), t: ti.i32, nsteps: ti.i32, dt: ti.f64,
                   budget: ti.i64, slack: ti.i64):
        """Thread t: read the batch's start state, meet the others, run the steps.

        Thread 0 waits up to _TEAM_WAIT spins for the other threads, then closes the
        arrival count: if one is missing (Taichi gave the team fewer threads, or the
        machine is busy), nobody steps and team_done stays -1 for the host to run the
        batch on one thread instead.
        """
        pend = self.pending[None]   # read before arriving: thread 0 changes them after
        need0 = self.need[None]
        box0 = self._drift_box()
        verdict = 0
        if t == 0:
            spins = 0
            seen = ti.atomic_max(self.sync[0], -1)
            while seen < self._team - 1 and spins < _TEAM_WAIT:
                seen = ti.atomic_max(self.sync[0], -1)
                spins += 1
            old = ti.atomic_add(self.sync[0], _TEAM_CLOSED)
            verdict = 2
            if old == self._team - 1:
                verdict = 1
            ti.atomic_max(self.sync[1], verdict)
        else:
            ti.atomic_add(self.sync[0], 1)
            verdict = ti.atomic_max(self.sync[1], 0)
            while verdict == 0:
                verdict = ti.atomic_max(self.sync[1], 0)
        if verdict == 1:
            self._team_steps(nbr, t, nsteps, dt, pend, need0, box0, budget, slack)

    @ti.kernel
    def _advance_team(self, nbr: ti.template(), nsteps: ti.i32, dt: ti.f64, budget: ti.i64,
                      slack: ti.i64):
        """``nsteps`` MD steps on the team's threads, one task (a 512-iteration split of
        the outer loop) per thread; see :meth:`_team_body`."""
        ti.loop_config(block_dim=_TEAM_SPLIT)
        for q in range(self._team * _TEAM_SPLIT):
            if q % _TEAM_SPLIT == 0:
                self._team_body(nbr, q // _TEAM_SPLIT, nsteps, dt, budget, slack)
