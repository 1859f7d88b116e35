"""Analysers: observers of a run that accumulate statistics from events and steps.

``granular.analysis.get(name)`` returns a registered analyser class (entry-point
group ``granular.analysers``; the HDF5 event log is registered as ``eventlog``, the
increment statistics as ``increments`` and ``fixed_increments``).
:class:`Analyser` is the base class to subclass. The scaling analysis of an ensemble is
in :mod:`granular.analysis.scaling`, the report's figures in
:mod:`granular.analysis.figures`.
"""

from granular.analysis.base import Analyser, NotComputedError, Results
from granular.registry import Registry

registry: Registry[Analyser] = Registry("granular.analysers", "analyser")
get = registry.get
available = registry.available
register = registry.register

__all__ = ["Analyser", "NotComputedError", "Results", "available", "get", "register",
           "registry"]
