"""granular: quasi-static deformation of rigid frictionless disc packings.

The physics follows Combe & Roux, PRL 85, 3628 (2000). Start with
:func:`prepare` (an isostatic sample), inspect it with :func:`isostaticity`.
"""

from granular.errors import (
    ConvergenceError,
    FileFormatError,
    GranularError,
    InputError,
    PackingError,
    PreparationError,
)
from granular.packing import Packing

__version__ = "0.1.0"

__all__ = [
    "ConvergenceError",
    "FileFormatError",
    "GranularError",
    "InputError",
    "Packing",
    "PackingError",
    "PreparationError",
    "__version__",
]
