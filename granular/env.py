"""The Gymnasium environment: a biaxial test driven one increment of q per step.

This is the only module of granular that imports gymnasium. Importing it
registers the environment id ``granular/Biaxial-v0`` (idempotently), so that::

    import granular.env
    env = gymnasium.make("granular/Biaxial-v0", packing=sample, driver="gqsm")

works; ``gymnasium.make("granular.env:granular/Biaxial-v0", ...)`` imports it
for you. The stepping loop is documented in ``docs/stepping.md``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from granular import drivers as _drivers
from granular import loading as _loading
from granular.drivers.base import Driver, InFlight, Rearrangement, is_real
from granular.errors import ConvergenceError, InputError, SampleFailedError, StopRequested
from granular.events import Event, EventBus, Observer, Snapshot, StepRecord
from granular.loading.base import LoadingPath, Strains
from granular.packing import Packing

#: The Gymnasium id under which :class:`BiaxialEnv` is registered.
ENV_ID = "granular/Biaxial-v0"
#: Version of the layout of :meth:`BiaxialEnv.checkpoint` (2: ``env/q_target`` in one
#: taken inside a step; a version 1 checkpoint reads as one taken between steps).
CHECKPOINT_VERSION = 2
#: Keys of the observation, in order.
OBS_KEYS = ("q", "eps11", "eps22", "eps_v", "W", "n_contacts")
#: Relative slack allowed on the q of a rearrangement outside the step's interval.
_Q_SLACK = 1e-12
#: Default ``failure_strain`` of :class:`BiaxialEnv`: a strain of either wall in one
#: rearrangement above it means the sample failed. The largest of the archived paper runs
#: (N >= 1024 up to q = 0.2 p) is 0.028; a sample of 64 discs past its failure jumps by 0.11.
FAILURE_STRAIN = 0.1


def rearrangement_strain(before: np.ndarray, after: np.ndarray, lengths0: np.ndarray) -> float:
    """The larger wall strain of one rearrangement: max_a |L_a(after) - L_a(before)| / L_a^0
    (dimensionless; the |d eps11| and |d eps22| of its event)."""
    return float(np.max(np.abs(np.asarray(after, float) - before) / lengths0))


def checked_failure_strain(value: Any) -> float | None:
    """``failure_strain`` as a float (None stays None); InputError unless it is positive
    and finite."""
    if value is not None and not (is_real(value) and 0 < value < np.inf):
        raise InputError(f"failure_strain must be a positive finite strain or None, got "
                         f"{value!r}")
    return None if value is None else float(value)


def check_failure(loading: LoadingPath, q: float, before: np.ndarray, after: np.ndarray,
                  failure_strain: float, moves: int | None = None) -> None:
    """SampleFailedError when a rearrangement at ``q`` from box ``before`` to ``after``
    strains a wall by more than ``failure_strain`` (:func:`rearrangement_strain`);
    ``moves`` (not None) says it is still in progress, that many moves in."""
    strain = rearrangement_strain(before, after, loading.lengths0)
    if strain <= failure_strain:
        return
    what = ("one rearrangement moved" if moves is None else
            f"a rearrangement in progress ({moves} moves so far) has moved")
    eps = loading.strains(before).eps22, loading.strains(after).eps22
    raise SampleFailedError(
        f"the sample failed at q = {q:.6g} ({q / loading.p:.4g} p): {what} a wall by a "
        f"strain of {strain:.3g} (eps22 {eps[0]:.4g} -> {eps[1]:.4g}), above "
        f"failure_strain = {failure_strain:g}; past its failure the staircase turns into "
        "unbounded strain")


class _Stopped(Exception):
    """Raised inside a step when ``run_to``'s ``stop`` asks for the run to end there."""


class BiaxialEnv(gymnasium.Env):
    """Quasi-static biaxial compression of a rigid frictionless disc packing.

    Card
    ----
    * **id**: ``granular/Biaxial-v0`` (deterministic: same seed, sample and
      actions give the same events).
    * **state**: a rigid isostatic equilibrium under the loading path at the
      current q (biaxial: sigma11 = p, sigma22 = p + q), held by the driver.
    * **action**: ``Box(shape=(1,), float64)``, the increment dq of the
      loading parameter (a stress, as p), in [-max_dq p, max_dq p] when the driver
      can unload and [0, max_dq p] otherwise (``max_dq`` is a multiple of p). A
      float or a 0-d array is accepted too.
    * **observation**: ``Dict`` of 0-d arrays: ``q`` (units of p), ``eps11``,
      ``eps22``, ``eps_v`` (strains from the lengths L^0 at reset, positive in
      compression, eps_v = -eps11 - eps22), ``W`` (the sum of the events' dW
      since reset, per unit initial area; float64) and ``n_contacts``
      (force-carrying contacts, int64).
    * **reward**: ``-dW`` summed over the step's events: the decrease of the
      load potential W = F1 L1 + F2 L2 per unit initial area L1^0 L2^0 during the
      rearrangements, i.e. the energy they dissipate (>= 0 for an exact
      quasi-static driver; 0 for a step without events).
    * **terminated**: True when the driver gives up (a ConvergenceError) or the sample
      fails (a rearrangement strains a wall by more than ``failure_strain``, 0.1; None:
      never; :func:`check_failure`), message in ``info["failure"]``. Reset to go on.
    * **truncated**: True when the driver ran out of its budget before the
      new equilibrium (a rearrangement flagged ``diagnostics["equilibrium"] ==
      0.0``, e.g. MD's step budget); ``info["truncated"]`` then says which and
      gives the figures. The state is not an equilibrium; stepping on lets the
      driver try again from it. Otherwise False (use a TimeLimit wrapper for a
      horizon).
    * **info**: ``events`` (list of :class:`~granular.events.Event`), ``step``,
      ``n_events`` (total since reset), ``q``.
    * **reset options**: ``packing`` (a Packing to start from instead of the
      constructor's), ``checkpoint`` (arrays of :meth:`checkpoint` to resume), ``stop``
      (a stop request the driver asks inside a long reset, MD's relaxation: see
      :meth:`reset`).

    ``packing=None`` prepares a fresh sample of ``n`` discs at every reset with
    :func:`granular.prepare.prepare`, seeded from ``self.np_random``. ``driver``
    and ``loading`` are registry names, classes or instances; ``driver_options``
    go to the driver's constructor. ``analysers`` are attached at once (see
    :meth:`attach`).

    Inside a step, where the driver yields :class:`~granular.drivers.base.InFlight`
    (GQSM's ``advance_resumable``, inside a long rearrangement), the observers that want
    checkpoints get ``on_checkpoint`` with one, at most every ``checkpoint_every_s``
    seconds (60): the event log commits there, so a crash in a cascade of hours loses
    a minute.
    """

    metadata = {"render_modes": []}

    def __init__(self, packing: Packing | None = None, driver: str | type | Driver = "gqsm",
                 loading: str | type | LoadingPath = "biaxial", p: float = 1.0, n: int = 256,
                 driver_options: Mapping[str, Any] | None = None,
                 analysers: Iterable[Observer] = (), max_dq: float = 0.05,
                 render_mode: str | None = None, checkpoint_every_s: float = 60.0,
                 failure_strain: float | None = FAILURE_STRAIN):
        if packing is not None and not isinstance(packing, Packing):
            raise InputError(f"packing must be a granular.Packing or None, got "
                             f"{type(packing).__name__}")
        if render_mode is not None:
            raise InputError(f"BiaxialEnv has no render modes, got render_mode={render_mode!r}")
        if not (is_real(max_dq) and np.isfinite(max_dq) and max_dq > 0):
            raise InputError(f"max_dq must be a positive finite number, got {max_dq!r}")
        if not (is_real(checkpoint_every_s) and checkpoint_every_s >= 0):
            raise InputError(f"checkpoint_every_s must be a number >= 0 (inf: never inside a "
                             f"step), got {checkpoint_every_s!r}")
        max_dq, checkpoint_every_s = float(max_dq), float(checkpoint_every_s)
        self.failure_strain = checked_failure_strain(failure_strain)
        if packing is None and not (isinstance(n, (int, np.integer)) and n >= 2):
            raise InputError(f"n must be an integer >= 2, got {n!r}")
        if not is_real(p):
            raise InputError(f"p must be a real number, got {p!r}")
        if driver_options is not None and not isinstance(driver_options, Mapping):
            raise InputError(f"driver_options must be a mapping of option names to values, "
                             f"got {type(driver_options).__name__}")
        try:
            analysers = list(analysers)
        except TypeError:
            raise InputError(f"analysers must be an iterable of Observers, got "
                             f"{type(analysers).__name__}") from None
        self.driver = _make_driver(driver, driver_options)
        if packing is not None:
            self.driver.check_boundary(packing)
        self.loading = _make_loading(loading, p)
        self.loading.check_driver(self.driver.name)
        self.p = self.loading.p
        self.n = int(packing.n if packing is not None else n)
        self.max_dq = max_dq   # a multiple of p
        self.checkpoint_every_s = checkpoint_every_s
        self.render_mode = None
        self._packing0 = packing
        self._bus = EventBus()

        low = -max_dq * self.p if self.driver.supports_unloading else 0.0
        self.action_space = spaces.Box(low=low, high=max_dq * self.p, shape=(1,), dtype=np.float64)
        big = np.iinfo(np.int64).max
        scalar = {k: spaces.Box(-np.inf, np.inf, shape=(), dtype=np.float64)
                  for k in OBS_KEYS[:-1]}
        # strains: L > 0 bounds eps11 and eps22 above by 1
        scalar["eps11"] = spaces.Box(-np.inf, 1.0, shape=(), dtype=np.float64)
        scalar["eps22"] = spaces.Box(-np.inf, 1.0, shape=(), dtype=np.float64)
        scalar["n_contacts"] = spaces.Box(0, big, shape=(), dtype=np.int64)
        self.observation_space = spaces.Dict(scalar)

        self._ready = False
        self._failed: str | None = None
        self._stop: Callable[[], bool] | None = None
        self.stopped = False
        self._init_counters()
        for a in analysers:
            self.attach(a)

    # --- analysers --------------------------------------------------------
    @property
    def analysers(self) -> tuple[Observer, ...]:
        """The attached observers, in order of notification."""
        return self._bus.observers

    def attach(self, analyser: Observer) -> Observer:
        """Attach an analyser (refused if it is attached anywhere already); returns it.

        Attached to an environment that has been reset, it receives ``on_reset``
        at once with the current state, so that it starts from there.
        """
        self._bus.attach(analyser)
        if self._ready:
            analyser.on_reset(self._snapshot(with_checkpoint=analyser.wants_checkpoint))
        return analyser

    def detach(self, analyser: Observer) -> None:
        """Detach an analyser; it concludes (``on_close``)."""
        self._bus.detach(analyser)

    # --- Gymnasium API ----------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Start a run at q = 0 from the sample (or resume from ``options["checkpoint"]``).

        Order: seed the RNG; pick the sample (``options["packing"]``, the
        constructor's, or a fresh one from ``prepare(n, seed=<from np_random>)``);
        L^0 := its lengths (``loading.reset``); ``driver.reset(packing, loading)``, or
        with a checkpoint ``driver.reset_to_restore``, ``driver.restore`` and the
        counters; then every analyser gets ``on_reset`` with one shared snapshot.

        ``options["stop"]`` (as ``run_to``'s) is the driver's ``should_stop`` during
        ``driver.reset``: where it answers True the driver abandons its reset and
        :class:`~granular.errors.StopRequested` propagates; no analyser has heard of the
        reset, and the environment needs another one before it steps.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"packing", "checkpoint", "stop"}
        if unknown:
            raise InputError(f"unknown reset option(s) {sorted(unknown)}; known: "
                             "['checkpoint', 'packing', 'stop']")
        stop = options.get("stop")
        if stop is not None and not callable(stop):
            raise InputError(f"reset option 'stop' must be a callable answering True to "
                             f"stop, or None, got {type(stop).__name__}")
        packing = options.get("packing", self._packing0)
        ckpt = options.get("checkpoint")
        if packing is None and ckpt is not None:
            raise InputError("resuming from a checkpoint needs the run's sample: pass "
                             "packing= to the constructor or options['packing']")
        if packing is None:
            from granular.prepare import prepare

            sample_seed = int(self.np_random.integers(0, 2**31 - 1))
            packing = prepare(self.n, seed=sample_seed, p=self.p)
        if not isinstance(packing, Packing):
            raise InputError(f"reset option 'packing' must be a Packing, got "
                             f"{type(packing).__name__}")
        env_part, driver_part = _split_checkpoint(ckpt) if ckpt is not None else (None, None)

        self._ready = False
        self._failed = None
        self.stopped = False
        self._packing = packing
        self._radii = packing.radii
        self.n = packing.n
        self.loading.reset(packing.lengths if env_part is None else env_part["lengths0"])
        _reset_driver(self.driver, packing, self.loading, stop, restoring=env_part is not None)
        self._init_counters(self.loading.lengths0)
        if env_part is not None:
            _restore_driver(self.driver, driver_part, packing.n)
            self._q = float(env_part["q"])
            self._step = int(env_part["step"])
            self._n_events = int(env_part["n_events"])
            self._W = float(env_part["W"])
            self._q_event = float(env_part["q_event"])
            self._lengths_event = np.array(env_part["lengths_event"], dtype=np.float64)
            if "q_target" in env_part:  # taken inside a step
                self._resume_target = float(env_part["q_target"])
        self._ready = True
        try:
            snap = self._snapshot(resumed=env_part is not None,
                                  with_checkpoint=self._bus.wants_checkpoint, start=True)
        except BaseException:
            self._ready = False  # a reset that failed leaves step() refused
            raise
        self._bus.reset(snap)
        return observation(snap), self._info([])

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool,
                                         dict[str, Any]]:
        """Raise q by dq = ``action`` and carry the sample to the new equilibrium.

        The step order (the one place it is written down)::

            dq = validate(action)            # InputError here: nothing has changed
            for r in driver.advance_resumable(q + dq):  # rearrangements, in order of q
                if r is InFlight:            # inside a rearrangement (GQSM cascades)
                    if stop(): a.on_checkpoint(snapshot with checkpoint); end   # run_to
                    every checkpoint_every_s: a.on_checkpoint(snapshot with checkpoint)
                    continue
                # (driver.should_stop() inside a step: StopRequested, state as before it)
                event = Event(r, q_event, lengths_event, loading)  # d eps, dW by the path
                q_event, lengths_event = r.q, r.lengths
                W += event.dW
                for a in analysers: a.on_event(event)   # the same object for all
            q = q + dq                       # (driver failure: q = driver's q, terminated)
            snapshot = Snapshot(driver.state(), checkpoint if wanted)   # one host copy
            for a in analysers: a.on_step(StepRecord(events, snapshot))
            return obs(snapshot), -sum(event.dW), failed, unconverged, {"events": events, ...}
        """
        if not self._ready:
            raise InputError("call reset() before step()")
        if self._failed is not None:
            raise InputError(f"the driver failed ({self._failed}); call reset()")
        dq = checked_action(action, self.max_dq, self.p, self.driver)
        q_target = self._q + dq
        resumed_target = self._resume_target
        if self._resume_target is not None:  # resumed inside a step: the same step only
            if not math.isclose(q_target, self._resume_target, rel_tol=1e-12, abs_tol=1e-15):
                raise InputError(f"this run resumed inside the step from q = {self._q:.12g} "
                                 f"to {self._resume_target:.12g}: finish it with dq = "
                                 f"{self._resume_target - self._q:.12g}, got {dq:.12g}")
            q_target, self._resume_target = self._resume_target, None
        step = self._step + 1
        events: list[Event] = []
        failure: str | None = None
        self._step_target = q_target
        try:
            for r in self.driver.advance_resumable(q_target):
                if isinstance(r, InFlight):
                    self._check_failure(None, r.moves)
                    if self._stop is not None and self._stop():
                        self._interim_checkpoint(force=True)
                        raise _Stopped
                    self._interim_checkpoint()
                    continue
                events.append(self._record(r, step, q_target))
                self._check_failure(events[-1])
        except ConvergenceError as exc:
            failure = f"{type(exc).__name__}: {exc}"
        except StopRequested:   # the driver abandoned the step whole: nothing has changed
            if events:
                raise RuntimeError(f"driver {self.driver.name!r} abandoned a step after "
                                   "reporting a rearrangement of it") from None
            self._resume_target = resumed_target
            raise
        finally:
            self._step_target = None
        self._last_commit = time.monotonic()
        self._step = step
        if failure is None:
            self._q = q_target
        else:
            self._failed = failure
            self._q = float(self.driver.state().q)
        snap = self._snapshot(with_checkpoint=self._bus.wants_checkpoint)
        if failure is None and not np.array_equal(snap.lengths, self._lengths_event):
            warnings.warn(f"driver {self.driver.name!r} changed the box without reporting a "
                          "rearrangement; strains and the event sum disagree", RuntimeWarning,
                          stacklevel=2)
        dw = float(sum(e.dW for e in events))
        record = StepRecord(step=step, dq=dq, q=self._q, strains=snap.strains, W=self._W,
                            n_contacts=snap.n_contacts, events=tuple(events),
                            n_events=self._n_events, snapshot=snap, failure=failure)
        self._bus.step(record)
        info = self._info(events)
        if failure is not None:
            info["failure"] = failure
        unconverged = [e for e in events if e.diagnostics.get("equilibrium", 1.0) == 0.0]
        if unconverged:
            e = unconverged[-1]
            figures = ", ".join(f"{k}={v:.6g}" for k, v in sorted(e.diagnostics.items()))
            info["truncated"] = (f"driver {self.driver.name!r} reached no equilibrium within "
                                 f"its budget at q = {e.q:.6g} ({figures})")
        reward = -dw if events else 0.0
        return (observation(snap), reward, failure is not None, bool(unconverged),
                info)

    def run_to(self, q_max: float, dq: float,
               on_step: Callable[[dict[str, Any]], None] | None = None, *,
               stop: Callable[[], bool] | None = None) -> str | None:
        """Step on from the current step index until q_max, in steps of dq.

        Step k (counted from the reset, so a resumed run goes on where it stopped) ends
        at q = min(k dq, q_max): :func:`steps_to` steps in all. ``on_step(info)`` is
        called after each step. Returns the driver's failure message, or None.

        ``stop()``, when given, is asked before each step and at each point inside a step
        where the run can be checkpointed (:class:`~granular.drivers.base.InFlight`).
        Once it answers True the run ends there: inside a step, a checkpoint is first
        committed to the observers that take them (the event log), and the environment
        needs a reset (from that checkpoint) before it steps again. The driver asks it
        too (:attr:`~granular.drivers.base.Driver.should_stop`), between the batches of a
        long step it cannot checkpoint (MD's relaxation): the step is then abandoned whole,
        the state stays the one before it (the environment steps on from there), and no
        observer hears of it. ``stopped`` is then True and None is returned.
        """
        check_positive_step(q_max, dq)
        n_total = steps_to(q_max, dq)
        self._stop, self.stopped = stop, False
        self.driver.should_stop = stop
        try:
            while self._step < n_total:
                if stop is not None and stop():
                    self.stopped = True
                    return None
                target = min((self._step + 1) * dq, q_max)
                terminated, info = self.step(target - self._q)[2::2]
                if on_step is not None:
                    on_step(info)
                if terminated:
                    return str(info.get("failure"))
        except _Stopped:
            self.stopped, self._ready = True, False  # the driver is halfway through a step
            return None
        except StopRequested:  # the driver abandoned the step: the state is the one before
            self.stopped = True
            return None
        finally:
            self._stop = self.driver.should_stop = None
        return None

    def close(self) -> None:
        """Conclude every analyser (the event log closes its file)."""
        self._bus.close()
        super().close()

    # --- state ------------------------------------------------------------
    @property
    def q(self) -> float:
        """The loading parameter now (units of p)."""
        return self._q

    @property
    def step_index(self) -> int:
        """Number of steps done since reset (counting those before a resume)."""
        return self._step

    @property
    def ready(self) -> bool:
        """Whether :meth:`step` may be called: the environment has been reset and was not
        stopped inside a step by :meth:`run_to` (then reset it from the checkpoint)."""
        return self._ready

    @property
    def n_events(self) -> int:
        """Number of events since reset (counting those before a resume)."""
        return self._n_events

    @property
    def lengths0(self) -> np.ndarray:
        """(2,) float64: the reference lengths L^0 of the strains."""
        return self.loading.lengths0.copy()

    @property
    def packing(self) -> Packing:
        """The current state as a Packing (metadata: the sample's plus q and L^0)."""
        self._require_ready()
        return self._snapshot().packing

    def checkpoint(self) -> dict[str, np.ndarray]:
        """Arrays from which ``reset(options={"checkpoint": ...})`` resumes exactly.

        Keys ``env/...`` hold the loop's counters (q, step, n_events, W, the q and
        lengths of the last event, L^0, and, taken inside a step, ``q_target``: its
        target), keys ``driver/...`` the driver's
        :meth:`~granular.drivers.base.Driver.checkpoint`. The resumed run must use the
        same sample, driver (and options) and loading path; one resumed inside a step
        must go on with that step (``run_to`` does).
        """
        self._require_ready()
        out = {
            "env/version": np.array(CHECKPOINT_VERSION, dtype=np.int64),
            "env/q": np.array(self._q, dtype=np.float64),
            "env/step": np.array(self._step, dtype=np.int64),
            "env/n_events": np.array(self._n_events, dtype=np.int64),
            "env/W": np.array(self._W, dtype=np.float64),
            "env/q_event": np.array(self._q_event, dtype=np.float64),
            "env/lengths_event": np.array(self._lengths_event, dtype=np.float64),
            "env/lengths0": np.array(self.loading.lengths0, dtype=np.float64),
        }
        if self._step_target is not None:
            out["env/q_target"] = np.array(self._step_target, dtype=np.float64)
        for key, value in self.driver.checkpoint().items():
            out[f"driver/{key}"] = np.array(value, copy=True)
        return out

    @property
    def run_options(self) -> dict[str, Any]:
        """What a log records: driver, options and option defaults (a log written before an
        option existed resumes), loading path, p, max_dq and failure_strain."""
        return {"driver": self.driver.name, "driver_options": dict(self.driver.options),
                "driver_defaults": dict(type(self.driver).defaults), "loading": self.loading.name,
                "p": self.p, "max_dq": self.max_dq, "failure_strain": self.failure_strain}

    # --- internals --------------------------------------------------------
    def _init_counters(self, lengths0: np.ndarray | None = None) -> None:
        self._q = 0.0
        self._step = 0
        self._n_events = 0
        self._W = 0.0
        self._q_event = 0.0
        self._lengths_event = (np.full(2, np.nan) if lengths0 is None
                               else np.array(lengths0, dtype=np.float64))
        self._lengths_before = self._lengths_event  # the box before the last event
        self._step_target: float | None = None  # the target of the step in progress
        self._resume_target: float | None = None  # that of a step resumed in the middle
        self._last_commit = time.monotonic()

    def _interim_checkpoint(self, force: bool = False) -> None:
        """Inside a step, at an InFlight: ``on_checkpoint`` to the observers that want
        checkpoints, if ``checkpoint_every_s`` has passed since the last checkpoint (the
        end of a step, a reset, or one inside a step), or if ``force``."""
        now = time.monotonic()
        if not self._bus.wants_checkpoint or (
                not force and now - self._last_commit < self.checkpoint_every_s):
            return
        self._bus.checkpoint(self._snapshot(with_checkpoint=True))
        self._last_commit = time.monotonic()

    def _require_ready(self) -> None:
        if not self._ready:
            raise InputError("call reset() first")

    def _check_failure(self, event: Event | None, moves: int = 0) -> None:
        """:func:`check_failure` of ``event`` (None: the rearrangement in progress)."""
        if self.failure_strain is None:
            return
        if event is None:
            args = float(self.driver.q), self._lengths_event, self.driver.box_lengths()
        else:
            args = event.q, self._lengths_before, self._lengths_event
        check_failure(self.loading, *args, self.failure_strain, None if event else moves)

    def _record(self, r: Rearrangement, step: int, q_target: float) -> Event:
        """Turn one rearrangement into an Event, update the counters, notify analysers."""
        lo, hi = sorted((self._q_event, q_target))
        slack = _Q_SLACK * max(self.p, abs(lo), abs(hi))
        if not (lo - slack <= float(r.q) <= hi + slack):
            raise RuntimeError(f"driver {self.driver.name!r} reported a rearrangement at "
                               f"q = {r.q!r}, outside [{lo}, {hi}] (events must come in order)")
        ev = Event.from_rearrangement(r, index=self._n_events, step=step,
                                      q_prev=self._q_event, lengths_prev=self._lengths_event,
                                      loading=self.loading)
        self._n_events += 1
        self._W += ev.dW
        self._q_event = ev.q
        self._lengths_before = self._lengths_event
        self._lengths_event = np.array(r.lengths, dtype=np.float64)
        self._bus.event(ev)
        return ev

    def _snapshot(self, resumed: bool = False, with_checkpoint: bool = False,
                  start: bool = False) -> Snapshot:
        """One snapshot of the driver's state, shared by all analysers (``start``: with
        the sample's configuration as ``start_u``, at a reset)."""
        ckpt = None
        if with_checkpoint:
            try:
                ckpt = self.checkpoint()
            except NotImplementedError:  # the driver cannot checkpoint: logs go on without
                ckpt = None
        st = self.driver.state()
        lengths = np.asarray(st.u, dtype=np.float64)[-2:]
        q = self._q if self._step_target is None else st.q  # inside a step: the driver's
        return Snapshot(step=self._step, n_events=self._n_events, q=q,
                        radii=self._radii, u=st.u,
                        contacts=np.stack([np.asarray(st.i), np.asarray(st.j)], axis=1),
                        forces=st.forces, lengths0=self.loading.lengths0,
                        strains=self.loading.strains(lengths), W=self._W,
                        metadata=self._packing.metadata, run=self.run_options,
                        resumed=resumed, checkpoint=ckpt, overlap_tol=st.overlap_tol,
                        boundary=self._packing.boundary,
                        start_u=self._packing.dofs if start else None)

    def _info(self, events: list[Event]) -> dict[str, Any]:
        return {"events": list(events), "step": self._step, "n_events": self._n_events,
                "q": self._q}


def checked_action(action: Any, max_dq: float, p: float, driver: Driver) -> float:
    """dq = ``action`` as a float, or InputError (nothing has changed yet): a real number
    (or an array of shape (1,)), finite, |dq| <= max_dq p, and >= 0 unless ``driver`` can
    unload."""
    try:
        raw = np.asarray(action)
        if raw.dtype.kind not in "iuf":  # no bools, strings, complex or objects
            raise TypeError(raw.dtype)
        arr = raw.astype(np.float64)
    except (TypeError, ValueError):
        raise InputError(f"dq must be a real number, got {action!r}") from None
    if arr.shape not in ((), (1,)):
        raise InputError(f"dq must be a number or an array of shape (1,), got shape "
                         f"{arr.shape}")
    dq = float(arr.reshape(()))
    if not np.isfinite(dq):
        raise InputError(f"dq must be finite, got {dq}")
    if abs(dq) > max_dq * p:
        raise InputError(f"|dq| = {abs(dq):.6g} exceeds max_dq p = {max_dq:.6g} p "
                         f"= {max_dq * p:.6g} (p = {p:.6g})")
    if dq < 0 and not driver.supports_unloading:
        raise InputError(f"driver {driver.name!r} cannot unload: dq must be >= 0, "
                         f"got {dq}")
    return dq


def observation(snap: Snapshot) -> dict[str, np.ndarray]:
    """The observation of :class:`BiaxialEnv` (:data:`OBS_KEYS`) from a snapshot."""
    s: Strains = snap.strains
    # (+ 0.0 turns the -0.0 of an unstrained box into 0.0)
    return {"q": np.array(snap.q + 0.0, dtype=np.float64),
            "eps11": np.array(s.eps11 + 0.0, dtype=np.float64),
            "eps22": np.array(s.eps22 + 0.0, dtype=np.float64),
            "eps_v": np.array(s.eps_v + 0.0, dtype=np.float64),
            "W": np.array(snap.W + 0.0, dtype=np.float64),
            "n_contacts": np.array(snap.n_contacts, dtype=np.int64)}


def steps_to(q_max: float, dq: float) -> int:
    """Steps of size dq from q = 0 to q_max, the last one shorter when dq does not divide it:
    ceil(q_max / dq), with a relative slack of 1e-9 for round-off."""
    return max(0, math.ceil(q_max / dq - 1e-9))


def check_positive_step(q_max: float, dq: float, q_name: str = "q_max",
                        dq_name: str = "dq") -> None:
    """InputError unless dq > 0 and q_max >= 0 are finite (named as the caller's user
    knows them: ``--q-max`` on the command line)."""
    if not (np.isfinite(dq) and dq > 0):
        raise InputError(f"{dq_name} must be a positive number, got {dq}")
    if not (np.isfinite(q_max) and q_max >= 0):
        raise InputError(f"{q_name} must be a finite number >= 0, got {q_max}")


def _make_driver(driver: str | type | Driver, options: Mapping[str, Any] | None) -> Driver:
    """A driver instance from a registry name, a class or an instance."""
    if isinstance(driver, Driver):
        if options:
            raise InputError("driver_options cannot be given with a driver instance")
        return driver
    cls = _drivers.get(driver)
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise InputError(f"{cls!r} is not a granular Driver class")
    return cls(**dict(options or {}))


def _make_loading(loading: str | type | LoadingPath, p: float) -> LoadingPath:
    """A loading path from a registry name, a class or an instance (whose p wins)."""
    if isinstance(loading, LoadingPath):
        return loading
    cls = _loading.get(loading)
    if not (isinstance(cls, type) and issubclass(cls, LoadingPath)):
        raise InputError(f"{cls!r} is not a granular LoadingPath class")
    return cls(p=p)


def _split_checkpoint(ckpt: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(env counters, driver arrays) of a checkpoint; InputError when it is not one."""
    if not isinstance(ckpt, Mapping):
        raise InputError(f"checkpoint must be a mapping of arrays, got {type(ckpt).__name__}")
    env = {k[4:]: v for k, v in ckpt.items() if k.startswith("env/")}
    drv = {k[7:]: np.asarray(v) for k, v in ckpt.items() if k.startswith("driver/")}
    need = {"version", "q", "step", "n_events", "W", "q_event", "lengths_event", "lengths0"}
    missing = need - set(env)
    if missing:
        names = sorted("env/" + m for m in missing)
        raise InputError(f"not a BiaxialEnv checkpoint: missing {names}")
    for key in ("version", "step", "n_events", "q", "W", "q_event"):
        v = np.asarray(env[key])
        integer = key in ("version", "step", "n_events")
        if v.shape != () or v.dtype.kind not in ("iu" if integer else "iuf") \
                or not np.isfinite(v) or (integer and v < 0):
            want = "a non-negative integer" if integer else "a finite number"
            raise InputError(f"checkpoint env/{key} must be {want}, got {env[key]!r}")
    for key in ("lengths0", "lengths_event"):
        v = np.asarray(env[key])
        if v.shape != (2,) or v.dtype.kind not in "iuf" or not np.all(np.isfinite(v)) \
                or not np.all(v > 0):
            raise InputError(f"checkpoint env/{key} must be two positive lengths, "
                             f"got {env[key]!r}")
    target = np.asarray(env.get("q_target", 0.0))
    if target.shape != () or target.dtype.kind not in "iuf" or not np.isfinite(target):
        raise InputError(f"checkpoint env/q_target must be a finite number, got "
                         f"{env.get('q_target')!r}")
    if int(env["version"]) > CHECKPOINT_VERSION:
        raise InputError(f"checkpoint version {int(env['version'])} is newer than this "
                         f"granular understands ({CHECKPOINT_VERSION})")
    return env, drv


def _reset_driver(driver: Driver, packing: Packing, loading: LoadingPath,
                  stop: Callable[[], bool] | None, restoring: bool) -> None:
    """``driver.reset(packing, loading)``, or ``driver.reset_to_restore`` where a
    checkpoint replaces what the reset would compute (``restoring``), with ``stop`` as the
    driver's ``should_stop`` meanwhile."""
    driver.should_stop = stop
    try:
        if restoring:
            driver.reset_to_restore(packing, loading)
        else:
            driver.reset(packing, loading, 0.0)
    finally:
        driver.should_stop = None


def _restore_driver(driver: Driver, data: dict[str, np.ndarray], n: int) -> None:
    """``driver.restore(data)``; InputError when the arrays do not make a state of n discs."""
    try:
        driver.restore(data)
        st = driver.state()
        u = np.asarray(st.u)
        sizes = {len(np.asarray(st.i)), len(np.asarray(st.j)), len(np.asarray(st.forces))}
    except InputError:
        raise
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise InputError(f"checkpoint does not fit driver {driver.name!r}: "
                         f"{type(exc).__name__}: {exc}") from None
    if u.shape != (2 * n + 2,) or not np.all(np.isfinite(u)) or len(sizes) != 1:
        raise InputError(f"checkpoint does not fit driver {driver.name!r} on {n} discs: "
                         f"configuration of shape {u.shape}, contact arrays of lengths "
                         f"{sorted(sizes)}")


def register_env() -> None:
    """Register :class:`BiaxialEnv` as ``granular/Biaxial-v0`` (no-op when it is already)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="granular.env:BiaxialEnv",
                           nondeterministic=False)


register_env()
