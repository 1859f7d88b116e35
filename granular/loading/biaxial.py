"""The biaxial test of the paper: sigma11 = p fixed, sigma22 = p + q."""

from __future__ import annotations

from granular.loading.base import LoadingPath, Strains


class Biaxial(LoadingPath):
    """F1 = p L2^0 (constant), F2 = (p + q) L1^0: the deviator q loads wall 2."""

    name = "biaxial"

    def wall_forces(self, q: float) -> tuple[float, float]:
        """F1 = p L2^0, F2 = (p + q) L1^0."""
        return self.p * float(self.lengths0[1]), (self.p + q) * float(self.lengths0[0])

    def wall_forces_rate(self, q: float) -> tuple[float, float]:
        """(0, L1^0)."""
        return 0.0, float(self.lengths0[0])


class Isotropic(LoadingPath):
    """sigma11 = sigma22 = p + q: F1 = (p + q) L2^0, F2 = (p + q) L1^0."""

    name = "isotropic"

    def wall_forces(self, q: float) -> tuple[float, float]:
        """F1 = (p + q) L2^0, F2 = (p + q) L1^0."""
        return (self.p + q) * float(self.lengths0[1]), (self.p + q) * float(self.lengths0[0])

    def wall_forces_rate(self, q: float) -> tuple[float, float]:
        """(L2^0, L1^0)."""
        return float(self.lengths0[1]), float(self.lengths0[0])

    def work_increment(self, q: float, d_strains: Strains) -> float:
        """dW = (p + q) d eps_v per unit initial area: both walls carry p + q."""
        return (self.p + q) * d_strains.eps_v
