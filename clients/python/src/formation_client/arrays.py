"""States as numpy arrays, and trajectories as stacks of them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, List, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .models import State

STATUS_OK = "ok"


@dataclass(frozen=True)
class StateArrays:
    """One state's vehicles in arrays, vehicle ``i`` at row ``i``:
    ``positions`` (n, 2) axle centres, ``headings`` (n,), ``velocities``
    (n, 2) world-frame from speed and heading, ``omegas`` (n,),
    ``handles`` (n, 2), ``errors`` (n,), ``clearances`` (n,) with NaN
    where nothing is in range, ``ok`` (n,) bool; and the leader's
    ``leader`` (2,), at ``tick`` and ``sim_time``."""

    tick: int
    sim_time: float
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    omegas: np.ndarray
    handles: np.ndarray
    errors: np.ndarray
    clearances: np.ndarray
    ok: np.ndarray
    leader: np.ndarray

    @classmethod
    def of(cls, s: "State") -> "StateArrays":
        vs = s.vehicles
        n = len(vs)
        raw = np.fromiter(
            (c for v in vs for c in (v.x, v.y, v.theta, v.speed, v.omega, v.handle.x, v.handle.y, v.error, np.nan if v.clearance is None else v.clearance)),
            dtype=float,
            count=9 * n,
        ).reshape(n, 9)
        speed, theta = raw[:, 3], raw[:, 2]
        return cls(
            tick=s.tick,
            sim_time=s.sim_time,
            positions=raw[:, 0:2].copy(),
            headings=theta.copy(),
            velocities=np.stack([speed * np.cos(theta), speed * np.sin(theta)], axis=1) if n else np.zeros((0, 2)),
            omegas=raw[:, 4].copy(),
            handles=raw[:, 5:7].copy(),
            errors=raw[:, 7].copy(),
            clearances=raw[:, 8].copy(),
            ok=np.array([v.status == STATUS_OK for v in vs], dtype=bool),
            leader=np.array([s.leader.position.x, s.leader.position.y]),
        )


@dataclass(frozen=True)
class Trajectory:
    """States over time, stacked: ``times`` (T,), ``ticks`` (T,),
    ``positions`` (T, n, 2), ``headings`` (T, n), ``handles`` (T, n, 2),
    ``errors`` (T, n), ``clearances`` (T, n), ``leader`` (T, 2), and the
    metrics' ``error_max``, ``error_rms``, ``min_clearance`` (NaN where
    nothing is in range) and ``contacts`` (T,)."""

    times: np.ndarray
    ticks: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    handles: np.ndarray
    errors: np.ndarray
    clearances: np.ndarray
    leader: np.ndarray
    error_max: np.ndarray
    error_rms: np.ndarray
    min_clearance: np.ndarray
    contacts: np.ndarray

    @classmethod
    def of(cls, states: Sequence["State"]) -> "Trajectory":
        arrays: List[StateArrays] = [s.arrays() for s in states]
        m = [s.metrics for s in states]
        return cls(
            times=np.array([a.sim_time for a in arrays]),
            ticks=np.array([a.tick for a in arrays], dtype=np.int64),
            positions=np.stack([a.positions for a in arrays]) if arrays else np.zeros((0, 0, 2)),
            headings=np.stack([a.headings for a in arrays]) if arrays else np.zeros((0, 0)),
            handles=np.stack([a.handles for a in arrays]) if arrays else np.zeros((0, 0, 2)),
            errors=np.stack([a.errors for a in arrays]) if arrays else np.zeros((0, 0)),
            clearances=np.stack([a.clearances for a in arrays]) if arrays else np.zeros((0, 0)),
            leader=np.stack([a.leader for a in arrays]) if arrays else np.zeros((0, 2)),
            error_max=np.array([x.formation_error_max for x in m]),
            error_rms=np.array([x.formation_error_rms for x in m]),
            min_clearance=np.array([np.nan if x.min_clearance is None else x.min_clearance for x in m]),
            contacts=np.array([x.contacts for x in m], dtype=np.int64),
        )

    def __len__(self) -> int:
        return len(self.times)


class Comparison:
    """Two sessions' states at the same ticks (``Session.compare``): ``a``
    and ``b`` are their :class:`Trajectory`, aligned row by row on
    ``ticks``; ``difference`` is how far apart each vehicle is, ``(T, n)``."""

    def __init__(self, ticks: Sequence[int], a: Sequence["State"], b: Sequence["State"]):
        self.ticks = np.array(list(ticks), dtype=np.int64)
        self.a = Trajectory.of(a)
        self.b = Trajectory.of(b)

    @property
    def difference(self) -> np.ndarray:
        if self.a.positions.shape != self.b.positions.shape:
            raise ValueError("the two sessions have different numbers of vehicles")
        return np.linalg.norm(self.a.positions - self.b.positions, axis=-1)

    def __len__(self) -> int:
        return len(self.ticks)
