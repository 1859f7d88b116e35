"""Drivers: methods that carry a packing from one equilibrium to the next as q changes.

``granular.drivers.get(name)`` returns a registered driver class (entry-point
group ``granular.drivers``); ``available()`` lists the names.
"""

from granular.drivers.base import Driver, DriverState, InFlight, Progress, Rearrangement
from granular.registry import Registry

registry: Registry[Driver] = Registry("granular.drivers", "driver")
get = registry.get
available = registry.available
register = registry.register

__all__ = ["Driver", "DriverState", "InFlight", "Progress", "Rearrangement", "available",
           "get", "register", "registry"]
