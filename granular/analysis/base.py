"""The analyser base class: hooks on reset, event and step, results in one container.

Modelled on MDAnalysis ``analysis/base.py``: the base class owns the dispatch and
subclasses fill hooks. Here the loop is the environment's, so the hooks are

``_prepare(snapshot)``
    a run starts (every ``env.reset``) or resumes; ``snapshot`` is the state;
``_on_event(event)``
    one :class:`~granular.events.Event`, in order;
``_on_step(record)``
    one :class:`~granular.events.StepRecord` after each ``env.step``;
``_on_checkpoint(snapshot)``
    inside a step, a checkpoint to keep (only if ``wants_checkpoint``);
``_conclude()``
    the analysis ends (``env.close()`` or ``env.detach(analyser)``): turn the
    accumulators into ``self.results``.

An analyser only ever sees those records, never the driver. Whether statistics
accumulate over several resets (several samples) or start afresh is the
subclass's choice, made in ``_prepare``.
"""

from __future__ import annotations

from typing import Any, ClassVar

from granular.errors import GranularError, InputError
from granular.events import Event, Observer, Snapshot, StepRecord


class NotComputedError(GranularError, AttributeError):
    """A result was read before the analyser produced it."""


class Results(dict):
    """The results of one analyser: a dict with attribute access.

    Reading a missing result raises :class:`NotComputedError` (an
    ``AttributeError``, so ``hasattr`` works) that says why it is missing.
    """

    def __init__(self, owner: str = "analyser", *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        object.__setattr__(self, "_owner", owner)
        object.__setattr__(self, "_concluded", False)

    def __getattr__(self, key: str) -> Any:
        if key.startswith("__"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError:
            if self._concluded:
                why = "it was not computed (known results: " + (", ".join(self) or "none") + ")"
            else:
                why = ("the analysis has not concluded yet: results are filled when the "
                       "environment is closed or the analyser detached")
            raise NotComputedError(f"{self._owner}: no result {key!r}; {why}") from None

    def __setattr__(self, key: str, value: Any) -> None:
        self[key] = value

    def __delattr__(self, key: str) -> None:
        try:
            del self[key]
        except KeyError:
            raise AttributeError(key) from None


class Analyser(Observer):
    """Base of every analyser. Subclasses set ``name`` and override the hooks.

    Do not override the ``on_*`` methods: they keep the bookkeeping (``n_runs``,
    ``n_events``, ``n_steps``, ``concluded``) and call the hooks. ``_conclude`` runs
    once per analysis, at close or detach, if a run was started. Results go into
    ``self.results`` (a :class:`Results`).
    """

    name: ClassVar[str] = ""

    def __init__(self) -> None:
        self.results = Results(type(self).__name__)
        self.n_runs = 0
        self.n_events = 0
        self.n_steps = 0
        self._running = False

    # --- dispatch (owned by the base class) ---------------------------------
    def on_reset(self, snapshot: Snapshot) -> None:
        """Start a run: calls ``_prepare``."""
        self._state_init()
        self.n_runs += 1
        self._running = True
        object.__setattr__(self.results, "_concluded", False)
        self._prepare(snapshot)

    def on_event(self, event: Event) -> None:
        """One event: calls ``_on_event``."""
        self._require_running("an event")
        self.n_events += 1
        self._on_event(event)

    def on_step(self, record: StepRecord) -> None:
        """One step: calls ``_on_step``."""
        self._require_running("a step")
        self.n_steps += 1
        self._on_step(record)

    def on_checkpoint(self, snapshot: Snapshot) -> None:
        """A checkpoint inside a step: calls ``_on_checkpoint``."""
        self._require_running("a checkpoint")
        self._on_checkpoint(snapshot)

    def on_close(self) -> None:
        """End of the analysis: calls ``_conclude`` once, if a run was started."""
        if not getattr(self, "_running", False):
            return
        self._running = False
        self._conclude()
        object.__setattr__(self.results, "_concluded", True)

    @property
    def concluded(self) -> bool:
        """True once ``_conclude`` has run (until the next reset)."""
        self._state_init()
        return bool(self.results._concluded)

    # --- hooks for subclasses -----------------------------------------------
    def _prepare(self, snapshot: Snapshot) -> None:
        """Called at every reset (a run starts or resumes from ``snapshot``)."""

    def _on_event(self, event: Event) -> None:
        """Called for every event, in order."""

    def _on_step(self, record: StepRecord) -> None:
        """Called after every environment step."""

    def _on_checkpoint(self, snapshot: Snapshot) -> None:
        """Called inside a step with a checkpoint (if ``wants_checkpoint``)."""

    def _conclude(self) -> None:
        """Called once when the analysis ends; fill ``self.results`` here."""

    # --- internals ----------------------------------------------------------
    def _state_init(self) -> None:
        """Tolerate subclasses whose ``__init__`` forgot ``super().__init__()``."""
        if "results" not in self.__dict__:
            Analyser.__init__(self)

    def _require_running(self, what: str) -> None:
        self._state_init()
        if not self._running:
            raise InputError(f"{type(self).__name__} received {what} before any reset: "
                             "attach analysers before env.reset() (or to a reset env)")

    def __repr__(self) -> str:
        return f"<{type(self).__name__}>"
