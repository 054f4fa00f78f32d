"""Runs of paused sessions, fast: a session's whole trajectory as arrays,
and parameter sweeps across many sessions advanced side by side."""

from __future__ import annotations

import copy
import csv
import itertools
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from .arrays import Trajectory
from .models import Metrics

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
    range), ``contacts``; and ``series``, each run's sampled times and
    errors; ``wall_s``, how long it all took."""

    keys: List[str]
    rows: List[Dict[str, Any]]
    series: List[Dict[str, np.ndarray]] = field(repr=False)
    wall_s: float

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
        """The error curves of every run, coloured by the first swept value,
        and the final error and settle time against it."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        key = self.keys[0] if self.keys else "seed"
        values = sorted({r[key] for r in self.rows})
        colour = {v: plt.cm.viridis(i / max(1, len(values) - 1)) for i, v in enumerate(values)}
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
        for r, s in zip(self.rows, self.series):
            a.plot(s["times"], s["errors"], color=colour[r[key]], lw=0.8, alpha=0.8)
        a.set_xlabel("sim time (s)")
        a.set_ylabel("formation error, max")
        a.set_yscale("log")
        a.set_title(f"error over time, coloured by {key}")
        xs = np.array([r[key] for r in self.rows], dtype=float)
        b.scatter(xs, [r["final_error"] for r in self.rows], s=14, label="final error")
        settle = [(x, r["settle_time"]) for x, r in zip(xs, self.rows) if r["settle_time"] is not None]
        if settle:
            c = b.twinx()
            c.scatter(*zip(*settle), s=14, marker="x", color="tab:orange", label="settle time")
            c.set_ylabel("settle time (s)", color="tab:orange")
        b.set_xlabel(key)
        b.set_ylabel("final error")
        b.set_yscale("log")
        b.set_title(f"{len(self.rows)} runs in {self.wall_s:.1f} s")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def sweep(client: "Client", preset: str, vary: Mapping[str, Sequence[Any]], seeds: Sequence[int] = (1,), until: Optional[float] = None,
          sample_every: float = 0.5, settle_below: float = 0.1, parallel: Optional[int] = None, spec: Optional[Dict[str, Any]] = None) -> SweepResult:
    """Runs ``preset`` (or ``spec``) for every combination of the ``vary``
    values and every seed, each as a paused session advanced to ``until``
    sim seconds (default the preset's duration) ``sample_every`` seconds at
    a time, ``parallel`` runs at once (default: all of them, side by side on
    the server; 1 runs them one after another). The sessions are deleted
    afterwards."""
    if sample_every <= 0:
        raise ValueError("sample_every must be positive")
    keys = list(vary)
    combos = list(itertools.product(*(list(vary[k]) for k in keys)))
    if until is None:
        until = next((p.duration for p in client.presets() if p.name == preset), None)
        if until is None:
            raise ValueError(f"no preset {preset!r}; give until=")
    runs = [(dict(zip(keys, c)), seed) for c in combos for seed in seeds]
    started = time.monotonic()

    def one(run: Any) -> Any:
        values, seed = run
        body: Dict[str, Any] = copy.deepcopy(spec) if spec else {}
        for k, v in values.items():
            _set(body, spec_path(k), v)
        session = client.create(preset=preset if spec is None else None, spec=body, seed=seed, paused=True, record=False)
        try:
            # The whole run in one request: the server steps it and samples
            # the metrics on the way (so runs side by side use its cores).
            info = session.last_info
            assert info is not None
            m: Metrics = info.metrics
            every = max(1, int(round(sample_every * info.rate_hz)))
            r = session.advance(until=until, sample_every=every)
            samples = r.samples or []
            times = [info.sim_time] + [x.sim_time for x in samples]
            errors = [m.formation_error_max] + [x.metrics.formation_error_max for x in samples]
            rms = [m.formation_error_rms] + [x.metrics.formation_error_rms for x in samples]
            m = r.metrics
        finally:
            try:
                session.delete()
            except Exception:
                pass
        row = {**values, "seed": seed, "settle_time": settle_time(times, errors, settle_below), "final_error": errors[-1],
               "final_error_rms": rms[-1], "min_clearance": m.min_clearance_run, "contacts": m.contacts}
        return row, {"times": np.array(times), "errors": np.array(errors)}

    workers = len(runs) if parallel is None else max(1, int(parallel))
    with ThreadPoolExecutor(max_workers=min(workers, 256)) as pool:
        results = list(pool.map(one, runs))
    return SweepResult(keys=keys, rows=[r for r, _ in results], series=[s for _, s in results], wall_s=time.monotonic() - started)
