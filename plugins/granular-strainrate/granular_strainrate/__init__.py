"""Strain-controlled loading, a granular plugin: wall 2 moves at a constant rate.

The loading parameter q is the imposed axial strain, q = eps22 =
-(L2 - L2^0)/L2^0, so wall 2 sits at L2(q) = L2^0 (1 - q) and is carried there at
dq/dt = ``strain_rate`` (per unit MD time). Wall 1 stays force-controlled with
F1 = p L2^0, as in the biaxial test. The stress on wall 2 is an output: see
:func:`wall2_stress`. Only the MD driver (``md``) can follow this path.

Registered through the entry point ``strain-rate`` of the group
``granular.loading``; granular itself never imports this package.
"""

from __future__ import annotations

import math

import numpy as np

from granular.errors import InputError
from granular.loading import LoadingPath, Strains

__all__ = ["StrainRate", "wall2_stress"]
__version__ = "0.1.0"

#: Wall code of wall 2 (y = L2) in contact pairs (i, -2); see granular.geometry.
WALL2 = -2


# --8<-- [start:class]
class StrainRate(LoadingPath):
    """Wall 2 at L2 = L2^0 (1 - q), moved at dq/dt = ``strain_rate``; F1 = p L2^0.

    ``strain_rate`` must be positive and finite (q per unit MD time). The
    environment refuses every driver but ``md`` when it is built.
    """

    name = "strain-rate"
    control = "strain"
    supported_drivers = ("md",)

    def __init__(self, p: float = 1.0, strain_rate: float = 1e-2):
        super().__init__(p)
        try:
            rate = float(strain_rate)
        except (TypeError, ValueError):
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise InputError(f"strain_rate must be a positive finite number (q per unit MD "
                             f"time), got {strain_rate!r}")
        self.strain_rate = rate
# --8<-- [end:class]

    def wall2_length(self, q: float) -> float:
        """L2(q) = L2^0 (1 - q): the imposed strain eps22 is q."""
        if not q < 1.0:
            raise InputError(f"an axial strain q = {q} would close the box (q < 1 needed)")
        return float(self.lengths0[1]) * (1.0 - q)

    def wall_forces(self, q: float) -> tuple[float, float]:
        """F1 = p L2^0 (imposed); F2 = p L1^0, the reference value only.

        Under strain control nothing imposes F2: it is the force that held wall 2
        at q = 0, returned so that a driver can check the reference state. The
        force during the test is measured (:func:`wall2_stress`).
        """
        return self.p * float(self.lengths0[1]), self.p * float(self.lengths0[0])

    def wall_forces_rate(self, q: float) -> tuple[float, float]:
        """(0, 0): F1 is constant and F2 is not imposed."""
        return 0.0, 0.0

    def work_increment(self, q: float, d_strains: Strains) -> float:
        """Work of the imposed force alone, per unit initial area: dW = -p d eps11.

        dW = F1 dL1 / (L1^0 L2^0) with F1 = p L2^0 and dL1 = -L1^0 d eps11. The
        work of the measured force on wall 2 is not part of the load potential.
        """
        return -self.p * d_strains.eps11


def wall2_stress(i: np.ndarray, j: np.ndarray, forces: np.ndarray,
                 lengths0: np.ndarray) -> float:
    """sigma22 = F2 / L1^0, F2 the sum of the normal forces of the disc-wall-2 contacts.

    ``i``, ``j``, ``forces`` are a driver state's contact pairs and forces (any
    driver: :class:`granular.drivers.DriverState`, or a snapshot's ``contacts``
    columns); ``lengths0`` the reference lengths. Units of p, compression positive,
    normalised by L1^0 as the paper's F2 = (p + q) L1^0 is; the measured deviator
    is ``wall2_stress(...) - p``.
    """
    j = np.asarray(j)
    f = np.asarray(forces, dtype=np.float64)
    return float(f[j == WALL2].sum()) / float(np.asarray(lengths0)[0])
