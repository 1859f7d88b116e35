"""Loading paths: how the wall forces depend on the loading parameter q.

``granular.loading.get(name)`` returns a registered path class (entry-point
group ``granular.loading``); :class:`LoadingPath` is the protocol.
"""

from granular.loading.base import LoadingPath, Strains
from granular.registry import Registry

registry: Registry[LoadingPath] = Registry("granular.loading", "loading path")
get = registry.get
available = registry.available
register = registry.register

__all__ = ["LoadingPath", "Strains", "available", "get", "register", "registry"]
