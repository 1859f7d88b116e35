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
- only the bodies the pairs name are copied (each rattler once, each network disc once
  per image met), and the whole is translated away from the walls of a box large
  enough that its walls are ten largest diameters from every body, so no wall binds.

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
        offset = rattler_offsets(n, self.rattler, ri, rj, shift)
        # the image of each body a pair needs: a rattler at its offset, a network disc at
        # the image the rattler of the pair sees; the bodies are the distinct (disc,
        # image), so each rattler is one body and a network disc one per image
        r_i, r_j = self.rattler[ri], self.rattler[rj]
        if not np.all(r_i | r_j):
            raise ValueError("ImagePusher: every pair must involve a rattler")
        img_i = np.where(r_i[:, None], offset[ri], offset[rj] - shift)
        img_j = np.where(r_j[:, None], offset[rj], offset[ri] + shift)
        ends = np.column_stack([np.concatenate([ri, rj]), np.concatenate([img_i, img_j])])
        keys, body = np.unique(ends.astype(np.int64).reshape(-1, 3), axis=0,
                               return_inverse=True)
        body = body.reshape(-1)
        self.src, self.img = keys[:, 0].copy(), keys[:, 1:].copy()
        self.movers = np.flatnonzero(self.rattler[self.src])
        self.margin = WALL_DISTANCE * 2.0 * float(np.max(radii))
        self.pusher = Pusher(np.asarray(radii, np.float64)[self.src], self.rattler[self.src],
                             body[: len(ri)], body[len(ri):], max_jump)

    def push(self, u: np.ndarray, exact: bool = True) -> tuple[np.ndarray, int]:
        """Clear the overlaps of the pairs at configuration u (not modified): (u after
        the pushes, trapped) as :meth:`~granular.drivers.obstacles.Pusher.push`, trapped
        a disc of the sample."""
        pos, lengths = geometry.split(u)
        out = np.array(u, dtype=np.float64)
        if len(self.src) == 0:
            return out, -1
        ext = np.take(pos, self.src, axis=0) + self.img * lengths
        move = self.margin - ext.min(axis=0)
        box = ext.max(axis=0) + move + self.margin
        start = ext + move
        v, trapped = self.pusher.push(np.concatenate([start.ravel(), box]), exact)
        pushed = v[:-2].reshape(-1, 2)
        m = self.movers[np.any(pushed[self.movers] != start[self.movers], axis=1)]
        out_pos = out[:-2].reshape(-1, 2)
        out_pos[self.src[m]] = pushed[m] - move - self.img[m] * lengths
        return out, (int(self.src[trapped]) if trapped >= 0 else int(trapped))
