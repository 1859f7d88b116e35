"""GQSM: the geometric quasi-static method with exact geometry (docs/gqsm.md).

State: a configuration u and a set A of n' = 2N' + 2 pairs (the network's
number of unknowns) whose gaps are held at targets sigma, h_A(u) = sigma. At
an equilibrium every sigma is 0: A is the isostatic contact network. Algorithm:

1. Forces are affine in q on a fixed network: G_A^T f = g(q) = g0 + (q - q0) g1,
   so f(q) = f0 + (q - q0) f1. The next event is the first q' in the direction
   of loading where some f_l(q') = 0. If the target comes first nothing moves.
2. Open l0 (a contact whose force vanished, or the largest traction). With the
   other gaps of A held, the configurations form a curve C with one degree of
   freedom, parametrised by the gap of l0: h_A(u) = sigma + s e_l0 is square
   with Jacobian G_A, tangent du/ds = G_A^-1 e_l0 and slope dW/ds = f_l0 (the
   generalised force of l0, negative for a traction). Each path step: a ratio
   test on the linearised gaps of nearby pairs predicts the first closing, the
   predictor moves along the tangent, Newton brings u back on C.
3. When a gap h_k reaches 0 (located by Newton on A \\ {l0} + {k}, square
   again), k replaces l0 in A. Forces at the fixed load: all compressive gives
   a new equilibrium (back to 1); else open the largest traction (back to 2), or with
   ``opening="steepest"`` the pair whose move lowers W fastest per unit displacement.

The paper's prescription holds every other contact closed during step 2, so a
contact of A can turn tensile on the way and W can reach a minimum along C
before anything closes. We then stop there, keep l0 in A as an open pair with
its gap frozen (sigma_l0 > 0), and carry on with the largest generalised force:
a traction to open, or a frozen open pair whose force is not zero, moved in the
direction that lowers W (if it closes back to 0 it is a contact again). Every
move lowers W, so the sequence ends; generically it ends with every sigma = 0.
This is coordinate descent of W in the gap coordinates, of which the paper's
algorithm is the case where no minimum is met along the way.

A disc whose third contact left A earlier in the cascade keeps two pairs of A:
it carries no force and only follows its neighbours along C. Where those two
contacts become collinear, C turns back with the rest of the network at an
extremum, so W and h_l0 are stationary together and G_A is singular (its
tangent moves only such discs). At a minimum of W that is such a fold, those
discs are released as rattlers (as at the end of a rearrangement); G_A is
regular again and the cascade goes on from its forces, l0 open and frozen.

Rattlers are hard obstacles that never carry force
(:mod:`granular.drivers.obstacles`): after every path step a rattler the network
overlaps is pushed aside by the least displacement; a rattler (or a cluster of
k rattlers) that cannot be cleared is trapped, and joins the network at the
point where it jams, with its 3 (2k + 1) contacts, replacing l0.

The package, one part of the method in each module:

- :mod:`~granular.drivers.gqsm.linalg`: G_A, its sparse LU (the column order kept
  across a cascade, row replacements, refinement), the forces and Newton;
- :mod:`~granular.drivers.gqsm.path`: step 2, the path along the mechanism (tangent,
  predictor and corrector, minima of W and folds of C);
- :mod:`~granular.drivers.gqsm.closure`: locating the pair that closes in a step;
- :mod:`~granular.drivers.gqsm.rattlers`: the rattler pushes, the jam point, recruits
  and releases;
- :mod:`~granular.drivers.gqsm.cascade`: steps 1 and 3, the events along the load and
  the moves of a rearrangement;
- :mod:`~granular.drivers.gqsm.driver`: :class:`GQSMDriver`, its options, state and
  checkpoints;
- :mod:`~granular.drivers.gqsm.failures`: the errors they raise.
"""

from __future__ import annotations

from granular.drivers.gqsm.cascade import (
    NUDGE_PAIRS,
    Cascade,
    network_digest,
    next_vanishing_force,
    nudge_ladder,
    steepest_opening,
)
from granular.drivers.gqsm.closure import OVERSHOT_GAP
from granular.drivers.gqsm.driver import MOVES_PER_DISC, OPENINGS, GQSMDriver
from granular.drivers.gqsm.failures import LimitError, MechanismError, _Overshot
from granular.drivers.gqsm.linalg import (
    KLU_PIVOT_TOL,
    KeptOrdering,
    KluLU,
    RowReplaced,
    chord_newton,
    refined_solve,
    sparse_lu,
)
from granular.drivers.gqsm.path import FOLD_TOL, ratio_test
from granular.drivers.gqsm.rattlers import (
    MAX_PUSH_TRIES,
    RECRUIT_TOL,
    TOUCH_TOL,
    TRAP_TOL,
    jammed_subset,
)

__all__ = [
    "FOLD_TOL", "MAX_PUSH_TRIES", "MOVES_PER_DISC", "NUDGE_PAIRS", "OPENINGS", "OVERSHOT_GAP",
    "KLU_PIVOT_TOL", "RECRUIT_TOL", "TOUCH_TOL", "TRAP_TOL", "Cascade", "GQSMDriver",
    "KeptOrdering", "KluLU", "LimitError", "MechanismError", "RowReplaced", "_Overshot",
    "chord_newton", "jammed_subset", "network_digest", "next_vanishing_force", "nudge_ladder",
    "ratio_test", "refined_solve", "sparse_lu", "steepest_opening",
]
