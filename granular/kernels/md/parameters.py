"""Numerical parameters of the MD engine and the halt codes its kernels share.

The physics behind each value is in :mod:`granular.kernels.md`; the adaptive team's
parameters are in :mod:`granular.kernels.md.policy`.
"""

#: Automatic time step factor: dt = DT_FACTOR sqrt(m_min / k_n).
DT_FACTOR = 0.1
#: Default Verlet skin, in units of the largest diameter.
SKIN = 0.1
#: Default neighbours stored per disc before the list grows (a 64-byte row; half lists
#: in dense packings hold <= 8).
NEIGHBOUR_CAPACITY = 16
#: FIRE parameters of Bitzek et al., PRL 97, 170201 (2006).
FIRE_N_MIN, FIRE_F_INC, FIRE_F_DEC, FIRE_ALPHA0, FIRE_F_ALPHA = 5, 1.1, 0.5, 0.1, 0.99
#: Default FIRE maximal step, in units of sqrt(m_min / k_n) (7 automatic MD steps). Stiff
#: local modes have omega up to ~2.5-3.5 sqrt(k_n / m_min), and Verlet needs omega dt < 2:
#: Bitzek's 10 MD steps sat at that limit and stalled FIRE at N = 4900.
FIRE_DT_MAX = 0.7

# Codes of the halt flag that stops a batch of steps early (_CELL_SMALL: a periodic
# cell became shorter than three cell-grid cutoffs, 3 (2 R_max + skin), along an axis).
_RUNNING, _OVERFLOW, _CONVERGED, _NONFINITE, _CELL_SMALL = 0, 1, 2, 3, 4

# Slots of the ``par`` field, the physical parameters that the kernels read at run time
# (so that an engine with other values reuses the kernels compiled for its shape). Each
# is the value the host computes in float64: k_n; skin; the largest change of a wall
# position (cell length) since the last build, skin / 2 in a box (0.21 skin in a
# periodic cell); the squared threshold of a disc's move since the last build,
# (skin / 2)^2 in a box ((0.44 skin)^2 in a periodic cell, its non-affine move; see
# :mod:`granular.kernels.md.periodic`); the wall (cell length) mass M; the smallest cell
# side 2 R_max + skin.
_K_N, _SKIN, _HALF_SKIN, _MOVE2, _WALL_MASS, _CELL_MIN = range(6)
_NPAR = 6

#: Discs that the fields of the smallest size class hold. Kernels are compiled for the
#: fields' shapes, not for N (which they read at run time), so every engine of a size
#: class shares its kernels: N up to DISC_SLOTS_MIN, then each power of two.
DISC_SLOTS_MIN = 1024


def disc_slots(n: int) -> int:
    """Discs the fields of an engine of ``n`` discs hold: max(DISC_SLOTS_MIN, 2^ceil(log2 n))."""
    return max(DISC_SLOTS_MIN, 1 << max(0, int(n) - 1).bit_length())


def list_slots(capacity: int) -> int:
    """Entries per row of the neighbour-list field that holds ``capacity`` entries per
    disc: max(NEIGHBOUR_CAPACITY, 2^ceil(log2 capacity)), so that a list that grows
    changes its field (and compiles its kernels again) only at powers of two."""
    return max(NEIGHBOUR_CAPACITY, 1 << max(0, int(capacity) - 1).bit_length())
