"""Analysers: observers of a run that accumulate statistics from events and steps.

``granular.analysis.get(name)`` returns a registered analyser class (entry-point
group ``granular.analysers``; the HDF5 event log is registered as ``eventlog``).
:class:`Analyser` is the base class to subclass.
"""

from granular.analysis.base import Analyser, NotComputedError, Results
from granular.registry import Registry

registry: Registry[Analyser] = Registry("granular.analysers", "analyser")
get = registry.get
available = registry.available
register = registry.register

__all__ = ["Analyser", "NotComputedError", "Results", "available", "get", "register",
           "registry"]
