"""How a GQSM rearrangement fails (docs/gqsm.md): the errors every part of the driver raises.

A :class:`MechanismError` is a rearrangement that cannot be followed; a
:class:`LimitError` one that ran into a bound set by an option; ``_Overshot`` never
leaves a path step, whose length it halves.
"""

from __future__ import annotations

from granular.errors import ConvergenceError


class MechanismError(ConvergenceError):
    """A rearrangement that cannot be followed (energy stops decreasing, trapped rattler)."""


class LimitError(MechanismError):
    """A rearrangement ran into a bound set by an option (``max_iterations``,
    ``max_path_steps``): never tried again with a nudge of the load."""


class _Overshot(MechanismError):
    """The located closure of a path step is not its first: a shorter step is needed."""
