"""Runs of paused sessions, fast: a session's whole trajectory as arrays;
and parameter sweeps, as one experiment on the server."""

from __future__ import annotations

import copy
import csv
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from .arrays import Trajectory

if TYPE_CHECKING:  # pragma: no cover
    from .client import Client, Session

GAINS = {"k_vl", "k_iv", "k_ob", "k_f", "clip", "sensing_range", "rotation", "vehicle_repulsion", "k_vv", "vehicle_range",
         "vehicle_rotation"}
LEADER_LIMITS = {"max_speed", "max_accel", "max_turn_rate", "teleop_timeout"}


#: What one advance may answer with (the server's limits).
MAX_SAMPLES = 20_000
MAX_SAMPLED_STATES = 100_000


def trajectory(session: "Session", duration: float, every: int = 1) -> Trajectory:
    """Advances the paused ``session`` ``duration`` sim seconds and returns
    the trajectory from the state now to the end, a state every ``every``
    ticks (``1 + duration·rate/every`` of them). The server steps and
    samples; each request carries as many states as it allows (20,000, or
    100,000 vehicle states), so a small formation's run is one request."""
    if duration <= 0:
        raise ValueError("duration must be positive")
    if every < 1:
        raise ValueError("every must be 1 or more")
    info = session.info()
    if info.status != "paused":
        raise ValueError(f"session {session.id} is {info.status}; a trajectory is taken from a paused session (pause it, or create it with paused=True)")
    ticks = int(round(duration * info.rate_hz))
    per_request = max(1, min(MAX_SAMPLES, MAX_SAMPLED_STATES // max(1, info.vehicles)) - 1)
    states = [session.state()]
    done = 0
    while done < ticks:
        n = min(every * per_request, ticks - done)
        r = session.advance(steps=n, sample_every=every, sample_states=True)
        got = r.states or []
        # The last step is sampled too; keep it only where the grid puts one,
        # or at the very end.
        for st in got:
            if (st.tick - states[0].tick) % every == 0 or st.tick == states[0].tick + ticks:
                if st.tick != states[-1].tick:
                    states.append(st)
        done += n
    return Trajectory.of(states)


def settle_time(times: Sequence[float], errors: Sequence[float], below: float) -> Optional[float]:
    """The first time from which ``errors`` stay below ``below`` to the end; None if they never do."""
    settled: Optional[float] = None
    for t, e in zip(times, errors):
        if e < below:
            if settled is None:
                settled = t
        else:
            settled = None
    return settled


def spec_path(key: str) -> List[str]:
    """Where a swept name goes in a session spec: a gain (``k_vl``) under
    ``params.gains``, a leader limit under ``params.leader_limits``, else
    the dotted path as written (``params.vehicle.body_radius``, ``seed``)."""
    if key in GAINS:
        return ["params", "gains", key]
    if key in LEADER_LIMITS:
        return ["params", "leader_limits", key]
    return key.split(".")


def _set(spec: Dict[str, Any], path: Sequence[str], value: Any) -> None:
    d = spec
    for k in path[:-1]:
        if not isinstance(d.get(k), dict):
            d[k] = {}
        d = d[k]
    d[path[-1]] = value


@dataclass
class SweepResult:
    """One row per run: the swept values, ``seed``, ``settle_time`` (sim
    s, None if never), ``final_error`` (max), ``final_error_rms``,
    ``min_clearance`` (smallest over the run, None if nothing came in
    range), ``contacts``; ``wall_s``, how long it all took; and
    ``experiment``, the server's whole table (every metric, each run
    reopenable as a session)."""

    keys: List[str]
    rows: List[Dict[str, Any]]
    wall_s: float
    experiment: Any = field(default=None, repr=False)

    COLUMNS = ["seed", "settle_time", "final_error", "final_error_rms", "min_clearance", "contacts"]

    def to_csv(self, out: Any) -> None:
        """Writes the table to a path or an open text file."""
        if hasattr(out, "write"):
            self._write(out)
        else:
            with open(out, "w", newline="") as f:
                self._write(f)

    def _write(self, f: Any) -> None:
        w = csv.writer(f)
        w.writerow(self.keys + self.COLUMNS)
        for r in self.rows:
            w.writerow(["" if r[c] is None else r[c] for c in self.keys + self.COLUMNS])

    def plot(self, path: Any) -> None:
        """The final error and the settle time against the first swept
        value: each run a dot, the mean over seeds a line."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        key = self.keys[0] if self.keys else "seed"
        xs = np.array([float(r[key]) for r in self.rows])
        values = sorted(set(xs.tolist()))
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
        final = np.array([r["final_error"] for r in self.rows], dtype=float)
        a.scatter(xs, final, s=14, alpha=0.6, label="each run")
        a.plot(values, [final[xs == v].mean() for v in values], marker="o", label="mean over seeds")
        a.set_xlabel(key)
        a.set_ylabel("final error, max")
        a.set_yscale("log")
        a.legend(fontsize=8)
        settle = np.array([np.nan if r["settle_time"] is None else r["settle_time"] for r in self.rows], dtype=float)
        b.scatter(xs, settle, s=14, marker="x", color="tab:orange", label="each run that settled")
        b.set_xlabel(key)
        b.set_ylabel("settle time (s)")
        b.legend(fontsize=8)
        fig.suptitle(f"{len(self.rows)} runs in {self.wall_s:.1f} s")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def sweep(client: "Client", preset: str, vary: Mapping[str, Sequence[Any]], seeds: Sequence[int] = (1,), until: Optional[float] = None,
          settle_below: float = 0.1, spec: Optional[Dict[str, Any]] = None, progress: bool = False) -> SweepResult:
    """Runs ``preset`` (with ``spec``'s overrides) for every combination of
    the ``vary`` values and every seed, ``until`` sim seconds each (default
    the preset's duration), as one experiment stepped in batch on the
    server (``Client.experiment``). A swept name is a gain (``k_vl``), a
    leader limit (``max_speed``) or a dotted path (``params.vehicle.body_radius``).
    ``settle_time`` is when the largest error went below ``settle_below``
    to stay there to the end."""
    keys = list(vary)
    paths = {k: ".".join(spec_path(k)) for k in keys}
    base: Dict[str, Any] = copy.deepcopy(spec) if spec else {}
    e = client.experiment(preset=preset, spec=base, vary={paths[k]: list(vary[k]) for k in keys}, seeds=list(seeds),
                          until=until, settle_below=settle_below, settle_for=0.0, progress=progress)
    rows = [{**{k: r["values"][paths[k]] for k in keys}, "seed": r["seed"], "settle_time": r["settling_time"],
             "final_error": r["final_error_max"], "final_error_rms": r["final_error_rms"], "min_clearance": r["min_clearance"],
             "contacts": r["contacts"]} for r in e.rows]
    return SweepResult(keys=keys, rows=rows, wall_s=e.wall_s, experiment=e)
