"""The unloading test: load a sample from q = 0 to q_max in steps of dq, unload it to 0 in
the same steps, and compare the strain at every q of the grid.

Within the ASD (docs/asd.md) the map q -> du is single-valued: each event of loading is
an event of unloading read backwards, at the same q, so eps22 on the way down equals
eps22 on the way up at every q, and the sample ends at its reference state (eps22 = 0
exactly). GQSM follows the exact geometry, whose rearrangements dissipate energy: its
unloading need not retrace anything. :func:`unloading_test` measures the difference for
any driver that can unload; ``granular reproduce --driver asd`` runs it on the first
samples of each size (docs/results.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from granular import drivers
from granular.env import BiaxialEnv, check_positive_step, steps_to
from granular.errors import InputError
from granular.packing import Packing


@dataclass(frozen=True)
class UnloadingResult:
    """The strains of one load-unload cycle on the grid q_k = min(k dq, q_max).

    ``eps22_up[k]`` and ``eps22_down[k]`` are eps22 (positive in compression, no unit)
    at q_k on loading and on unloading; ``max_difference`` is max_k |up - down|,
    ``back_at_zero`` is eps22 when q is back at 0, ``events_up`` and ``events_down`` count
    the events of each half, ``max_event_q_difference`` is the Hausdorff distance (units
    of p) between the q of the events of loading and those of unloading: the farthest any
    event of one half is from the nearest of the other (0 when they happen at the same
    q; a degenerate cascade, several pivots at one q, may be crossed by another number
    of pivots the other way, so the counts may differ where the q do not; nan when only
    one half has events). ``completed`` is False when ``stop`` ended the cycle
    early (then nothing else is meaningful); ``failure`` is the driver's message if it
    gave up. ``driver_options`` are those the driver was given."""

    driver: str
    n: int
    seed: int
    q_max: float
    dq: float
    q: np.ndarray
    eps22_up: np.ndarray
    eps22_down: np.ndarray
    events_up: int
    events_down: int
    max_event_q_difference: float
    cpu_s: float
    completed: bool = True
    failure: str | None = None
    driver_options: dict[str, Any] = field(default_factory=dict)

    @property
    def max_difference(self) -> float:
        """max_k |eps22 on loading - eps22 on unloading| at q_k (nan if not completed)."""
        if not self.completed or not len(self.q):
            return float("nan")
        return float(np.max(np.abs(self.eps22_up - self.eps22_down)))

    @property
    def back_at_zero(self) -> float:
        """eps22 at q = 0 after unloading (nan if not completed)."""
        return float(self.eps22_down[0]) if self.completed and len(self.q) else float("nan")

    @property
    def max_eps22(self) -> float:
        """The largest eps22 on loading: the scale of the differences."""
        return float(np.max(np.abs(self.eps22_up))) if len(self.eps22_up) else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the arrays as lists, the derived figures added)."""
        d = asdict(self)
        for key in ("q", "eps22_up", "eps22_down"):
            d[key] = [float(x) for x in d[key]]
        return {**d, "max_difference": self.max_difference, "back_at_zero": self.back_at_zero,
                "max_eps22": self.max_eps22}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UnloadingResult:
        """Inverse of :meth:`to_dict`."""
        fields = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        for key in ("q", "eps22_up", "eps22_down"):
            fields[key] = np.asarray(fields[key], dtype=np.float64)
        return cls(**fields)


def hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    """max(max_i min_j |a_i - b_j|, max_j min_i |a_i - b_j|): 0 when both are empty, nan
    when one is."""
    if not len(a) and not len(b):
        return 0.0
    if not len(a) or not len(b):
        return float("nan")
    d = np.abs(a[:, None] - b[None, :])
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def _grid(q_max: float, dq: float) -> np.ndarray:
    """q_k = min(k dq, q_max), k = 0 ... steps_to(q_max, dq) (units of p)."""
    return np.minimum(np.arange(steps_to(q_max, dq) + 1) * dq, q_max)


def _walk(env: BiaxialEnv, targets: np.ndarray, stop: Callable[[], bool]
          ) -> tuple[list[float], list[float], str | None, bool]:
    """Step ``env`` to each q of ``targets`` in turn: (eps22 at each, q of every event,
    driver failure or None, whether ``stop`` ended the walk first)."""
    eps22, event_q = [], []
    for target in targets:
        if stop():
            return eps22, event_q, None, True
        obs, _, terminated, _, info = env.step(float(target) - env.q)
        event_q += [float(e.q) for e in info["events"]]
        if terminated:
            return eps22, event_q, str(info.get("failure")), False
        eps22.append(float(obs["eps22"]))
    return eps22, event_q, None, False


def unloading_test(packing: Packing, q_max: float = 0.2, dq: float = 1e-3, *,
                   driver: str = "asd", driver_options: Mapping[str, Any] | None = None,
                   seed: int = -1, stop: Callable[[], bool] | None = None) -> UnloadingResult:
    """Load ``packing`` biaxially (p = 1) from q = 0 to ``q_max`` in steps of ``dq``, then
    unload it to 0 on the same grid, recording eps22 at every q_k (see
    :class:`UnloadingResult`). ``seed`` is only recorded. ``stop()`` is asked before each
    step; once it answers True the cycle ends with ``completed`` False."""
    check_positive_step(q_max, dq)
    cls = drivers.get(driver)
    if not cls.supports_unloading:
        raise InputError(f"driver {driver!r} cannot unload")
    stop = stop or (lambda: False)
    c0 = time.process_time()
    env = BiaxialEnv(packing, driver=driver, driver_options=dict(driver_options or {}),
                     max_dq=max(dq, q_max))
    try:
        obs, _ = env.reset()
        q = _grid(q_max, dq)
        up, q_up, failure, stopped = _walk(env, q[1:], stop)
        down, q_down = [], []
        if failure is None and not stopped:
            down, q_down, failure, stopped = _walk(env, q[-2::-1], stop)
    finally:
        env.close()
    done = failure is None and not stopped
    eps0 = float(obs["eps22"])
    gap = hausdorff(np.asarray(q_up), np.asarray(q_down)) if done else float("nan")
    return UnloadingResult(
        driver=driver, n=int(packing.n), seed=int(seed), q_max=float(q_max), dq=float(dq),
        q=q if done else np.zeros(0), eps22_up=np.asarray([eps0, *up]) if done else np.zeros(0),
        eps22_down=np.asarray([*down[::-1], float(up[-1]) if up else eps0]) if done
        else np.zeros(0),
        events_up=len(q_up), events_down=len(q_down), max_event_q_difference=gap,
        cpu_s=time.process_time() - c0, completed=not stopped, failure=failure,
        driver_options=dict(driver_options or {}))
