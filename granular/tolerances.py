"""Tolerances that more than one module uses, each named for what it bounds.

Lengths in units of the largest diameter d_max are marked so; the rattler tolerances
are absolute lengths (the units of the radii), at the round-off of the positions. The
statuses at the end are those a rattler push returns, the same from the numpy reference
(:func:`granular.drivers.obstacles.reference_sweeps`) and from its Taichi kernel
(:class:`granular.kernels.obstacles.RattlerSweeps`).

A tolerance that only one algorithm uses is defined beside it (GQSM's ``TOUCH_TOL``,
``RECRUIT_TOL``, ``TRAP_TOL`` in :mod:`granular.drivers.gqsm.rattlers` and ``FOLD_TOL``
in :mod:`granular.drivers.gqsm.path`; ASD's ``SMALL_PIVOT`` in
:mod:`granular.drivers.asd`).
"""

#: Default largest overlap a :class:`~granular.packing.Packing` accepts (units of d_max).
PACKING_OVERLAP_TOL = 1e-6
#: Gaps below this (units of d_max) count as contacts in a rigid packing.
CONTACT_TOL = 1e-9
#: Overlap of a rattler below which it is left where it is (round-off of the network
#: positions; absolute length).
RATTLER_OVERLAP_TOL = 5e-13
#: Extra clearance given to a pushed rattler, so that round-off leaves no overlap
#: (absolute length).
RATTLER_CLEARANCE = 1e-13

#: Status of a rattler push that cleared every overlap (a status >= 0 names a trapped
#: rattler).
CLEAR = -1
#: Status of a rattler push when overlaps remain after the sweeps.
OVERLAPS_LEFT = -2
#: Status of the kernel sweeps when a rattler's nearest free point lies behind a network
#: body: :class:`granular.drivers.obstacles.Pusher` then runs the numpy reference.
DETOUR = -3
