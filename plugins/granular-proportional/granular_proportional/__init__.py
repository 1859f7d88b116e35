"""Proportional loading at constant mean stress, a granular plugin.

The principal stresses are sigma11 = p - q/2 and sigma22 = p + q/2 (compression
positive, units of p): the mean stress (sigma11 + sigma22)/2 stays p and the
deviator sigma22 - sigma11 is q. The wall forces are the stresses times the
initial lengths of the walls they act on, F1 = sigma11 L2^0 and
F2 = sigma22 L1^0, so every wall stays in compression while |q| < 2p.

Registered through the entry point ``proportional`` of the group
``granular.loading``; granular itself never imports this package.
"""

from __future__ import annotations

from granular.loading import LoadingPath, Strains

__all__ = ["Proportional"]
__version__ = "0.1.0"


class Proportional(LoadingPath):
    """sigma11 = p - q/2, sigma22 = p + q/2: the deviator q at constant mean stress p.

    Any driver can follow it (``supported_drivers = None``): the load is affine in q.
    """

    name = "proportional"

    def stresses(self, q: float) -> tuple[float, float]:
        """(sigma11, sigma22) = (p - q/2, p + q/2), compression positive."""
        return self.p - 0.5 * q, self.p + 0.5 * q

    def wall_forces(self, q: float) -> tuple[float, float]:
        """F1 = (p - q/2) L2^0, F2 = (p + q/2) L1^0."""
        s11, s22 = self.stresses(q)
        return s11 * float(self.lengths0[1]), s22 * float(self.lengths0[0])

    def wall_forces_rate(self, q: float) -> tuple[float, float]:
        """(dF1/dq, dF2/dq) = (-L2^0 / 2, L1^0 / 2)."""
        return -0.5 * float(self.lengths0[1]), 0.5 * float(self.lengths0[0])

    def work_increment(self, q: float, d_strains: Strains) -> float:
        """Change of W = F1 L1 + F2 L2 at fixed q, per unit initial area L1^0 L2^0.

        dW = (F1 dL1 + F2 dL2) / (L1^0 L2^0) = -sigma11 d eps11 - sigma22 d eps22
           = p d eps_v + (q/2) (d eps11 - d eps22),
        with d eps_v = -d eps11 - d eps22. It is exact for a finite move at fixed q,
        because W is linear in the lengths.
        """
        return (self.p * d_strains.eps_v
                + 0.5 * q * (d_strains.eps11 - d_strains.eps22))
