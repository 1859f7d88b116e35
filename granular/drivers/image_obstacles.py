"""Rattler pushes in a periodic cell, by the walled pushes on an unwrapped copy.

:class:`~granular.drivers.obstacles.Pusher` (and its Taichi kernel) pushes rattlers out
of overlaps in the walled box. A periodic pair list (i, j, shift) is turned into a
walled one without images (docs/gqsm.md, "Periodic cells"):

- each cluster of rattlers linked by rattler-rattler pairs is unwrapped: rattler d is
  placed at r_d + a_d L with integer offsets a_d such that every pair (i, j, s) inside
  the cluster has a_j = a_i + s (a breadth-first walk; a cluster whose pairs wind
  around the cell has no such offsets and is refused, ConvergenceError);
- each network disc that a rattler meets through an image is a fixed copy (a ghost) at
  that image, r_j + (s + a_i) L: network discs do not move in a push, so a ghost is the
  image exactly;
- the whole is translated away from the walls of a box large enough that its walls are
  ten largest diameters from every body, so no wall ever binds.

The walled pusher then clears the overlaps; every rattler that moved is mapped back,
r_d = (pushed position) - translation - a_d L, and the others keep their bits. The
rattler a failed push names is a disc of the sample (ghosts are never rattlers).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from granular import geometry
from granular.drivers.obstacles import Pusher
from granular.errors import ConvergenceError

#: Distance from every body to the walls of the unwrapped box, in largest diameters.
WALL_DISTANCE = 10.0


def rattler_offsets(n: int, rattler: np.ndarray, ri: np.ndarray, rj: np.ndarray,
                    shift: np.ndarray) -> np.ndarray:
    """(n, 2) int64 image offsets a_d: a_j = a_i + s on every rattler-rattler pair
    (i, j, s), 0 for the first rattler of each cluster (in index order) and for every
    network disc. ConvergenceError when the pairs of a cluster wind around the cell."""
    offset = np.zeros((n, 2), dtype=np.int64)
    both = np.flatnonzero(rattler[ri] & (rj >= 0) & rattler[np.maximum(rj, 0)])
    links: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k in both.tolist():
        a, b, s = int(ri[k]), int(rj[k]), shift[k]
        links.setdefault(a, []).append((b, s))
        links.setdefault(b, []).append((a, -s))
    placed = np.zeros(n, dtype=bool)
    for root in sorted(links):
        if placed[root]:
            continue
        placed[root] = True
        todo = deque([root])
        while todo:
            a = todo.popleft()
            for b, s in links[a]:
                want = offset[a] + s
                if not placed[b]:
                    offset[b], placed[b] = want, True
                    todo.append(b)
                elif np.any(offset[b] != want):
                    raise ConvergenceError(f"rattlers {a} and {b} belong to a cluster that "
                                           f"winds around the periodic cell")
    return offset


class ImagePusher:
    """The pushes of :class:`~granular.drivers.obstacles.Pusher` for a periodic pair list
    (``ri``, ``rj``, ``shift``), each pair involving a rattler (module docstring).

    Built once per pair list and rattler flags, as a Pusher; :meth:`push` takes the
    configuration u of the periodic cell (its lengths included) and returns (u, trapped)
    as :meth:`Pusher.push` does.
    """

    def __init__(self, radii: np.ndarray, rattler: np.ndarray, ri: np.ndarray, rj: np.ndarray,
                 shift: np.ndarray, max_jump: float = 0.1):
        n = len(radii)
        self.n, self.rattler = n, np.asarray(rattler, bool)
        shift = np.asarray(shift, np.int64).reshape(-1, 2)
        self.offset = rattler_offsets(n, self.rattler, ri, rj, shift)
        # the image of each body that a pair needs: rattlers at their offsets, network
        # discs at the image the rattler of the pair sees (a ghost unless it is 0)
        r_i, r_j = self.rattler[ri], self.rattler[rj]
        img_j = np.where(r_j[:, None], 0, shift + self.offset[ri])   # network j seen by i
        img_i = np.where(r_i[:, None], 0, self.offset[rj] - shift)   # network i seen by j
        # (disc, image) of every body a pair needs; a ghost where the image is not 0
        disc = np.concatenate([ri, rj]).astype(np.int64)
        img = np.concatenate([img_i, img_j])
        ghost = img.any(axis=1)
        keys, slot = np.unique(np.column_stack([disc, img])[ghost], axis=0,
                               return_inverse=True)
        body = disc.copy()
        body[ghost] = n + slot.reshape(-1)
        ei, ej = body[: len(ri)], body[len(ri):]
        self.ghost_src = keys[:, 0].copy() if len(keys) else np.zeros(0, np.int64)
        self.ghost_img = keys[:, 1:].copy() if len(keys) else np.zeros((0, 2), np.int64)
        ext_radii = np.concatenate([radii, np.asarray(radii)[self.ghost_src]])
        ext_rattler = np.concatenate([self.rattler, np.zeros(len(self.ghost_src), dtype=bool)])
        self.margin = WALL_DISTANCE * 2.0 * float(np.max(radii))
        self.pusher = Pusher(ext_radii, ext_rattler, ei, ej, max_jump)

    def push(self, u: np.ndarray, exact: bool = True) -> tuple[np.ndarray, int]:
        """Clear the overlaps of the pairs at configuration u (not modified): (u after
        the pushes, trapped) as :meth:`~granular.drivers.obstacles.Pusher.push`."""
        pos, lengths = geometry.split(u)
        real = pos + self.offset * lengths
        ext = np.concatenate([real, pos[self.ghost_src] + self.ghost_img * lengths])
        move = self.margin - ext.min(axis=0)
        box = ext.max(axis=0) + move + self.margin
        start = ext + move
        v, trapped = self.pusher.push(np.concatenate([start.ravel(), box]), exact)
        pushed = v[:-2].reshape(-1, 2)[: self.n]
        moved = np.flatnonzero(self.rattler & np.any(pushed != start[: self.n], axis=1))
        out = np.array(u, dtype=np.float64)
        out_pos = out[:-2].reshape(-1, 2)
        out_pos[moved] = pushed[moved] - move - self.offset[moved] * lengths
        return out, trapped
