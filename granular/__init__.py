"""granular: quasi-static deformation of rigid frictionless disc packings.

The physics follows Combe & Roux, PRL 85, 3628 (2000). Start with
:func:`prepare` (an isostatic sample), inspect it with :func:`isostaticity`,
deform it step by step with :class:`BiaxialEnv` (a Gymnasium environment) and
record the events with :class:`EventLog`.
"""

from importlib.metadata import version

from granular.errors import (
    ConvergenceError,
    FileFormatError,
    FileInUseError,
    FileWriteError,
    GranularError,
    InputError,
    PackingError,
    PreparationError,
    SampleFailedError,
)
from granular.packing import Packing

#: The installed version (``version`` in pyproject.toml).
__version__ = version("granular")

# The function shadows its module's name on the package: ``granular.prepare(...)``
# is the function; ``from granular.prepare import PrepareOptions`` still reaches the
# module through sys.modules.
from granular.prepare import prepare  # noqa: E402
from granular.statics import isostaticity  # noqa: E402

#: Names exported lazily: importing ``granular`` must not pull gymnasium in.
_LAZY = {
    "BiaxialEnv": "granular.env",
    "Event": "granular.events",
    "Analyser": "granular.analysis.base",
    "EventLog": "granular.io.eventlog",
    "read_eventlog": "granular.io.eventlog",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'granular' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "Analyser",
    "BiaxialEnv",
    "ConvergenceError",
    "Event",
    "EventLog",
    "FileFormatError",
    "FileInUseError",
    "FileWriteError",
    "GranularError",
    "InputError",
    "Packing",
    "PackingError",
    "PreparationError",
    "SampleFailedError",
    "__version__",
    "isostaticity",
    "prepare",
    "read_eventlog",
]
