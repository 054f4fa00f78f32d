"""Experiments: many runs of a scenario in one request (``POST
/v1/experiments``), stepped in batch on the server, and their table."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .client import Client, Session

#: The metric columns of a run's row, in the server's order.
METRICS = ["final_error_max", "final_error_rms", "peak_error_max", "peak_error_rms", "settling_time", "min_clearance",
           "contacts", "vehicle_obstacle_contacts", "vehicle_vehicle_contacts", "faults", "control_effort", "path_length",
           "sim_time", "wall_ms"]


@dataclass
class Experiment:
    """An experiment's runs: ``keys`` (the varied settings' paths),
    ``rows`` (a dict per run: ``run``, ``values``, ``seed``, ``ended``,
    ``ticks`` and every metric), ``groups`` (per grid point, each metric's
    spread across seeds), ``info`` (as ``GET /v1/experiments/{id}``)."""

    client: "Client" = field(repr=False)
    id: int
    keys: List[str]
    rows: List[Dict[str, Any]] = field(repr=False)
    groups: List[Dict[str, Any]] = field(repr=False)
    info: Dict[str, Any] = field(repr=False)

    @property
    def wall_s(self) -> float:
        return float(self.info["elapsed_s"])

    def columns(self) -> Dict[str, np.ndarray]:
        """The table as numpy columns: ``run``, each varied setting by its
        path, ``seed``, ``ticks`` and every metric (NaN where a metric has
        no value, as a run that never settled)."""
        out: Dict[str, np.ndarray] = {"run": np.array([r["run"] for r in self.rows], dtype=np.int64)}
        for k in self.keys:
            out[k] = np.array([r["values"][k] for r in self.rows])
        out["seed"] = np.array([r["seed"] for r in self.rows], dtype=np.int64)
        out["ticks"] = np.array([r["ticks"] for r in self.rows], dtype=np.int64)
        for m in METRICS:
            out[m] = np.array([np.nan if r[m] is None else r[m] for r in self.rows], dtype=float)
        return out

    def table(self) -> Any:
        """A pandas DataFrame of :meth:`columns` when pandas is installed,
        else the columns themselves."""
        try:
            import pandas as pd
        except ImportError:
            return self.columns()
        return pd.DataFrame(self.columns())

    def csv(self) -> str:
        """The server's CSV of the runs."""
        r = self.client.http.get(f"v1/experiments/{self.id}/results", params={"format": "csv"})
        r.raise_for_status()
        return r.text

    def session(self, run: int, record: bool = False) -> "Session":
        """Opens run ``run`` as a session, paused at its start: advanced by
        its row's ``ticks``, its metrics are the run's."""
        from .client import Session

        info = self.client.request("POST", f"v1/experiments/{self.id}/runs/{int(run)}/session", {"record": record})
        s = Session(self.client, info["id"])
        return s

    def plot(self, path: Any, metric: str = "final_error_max") -> None:
        """``metric`` over the varied settings: against one, the mean across
        seeds with the band from its smallest to its largest and every run
        as a dot; against two, a heat map of the mean."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cols = self.columns()
        y = cols[metric]
        fig, ax = plt.subplots(figsize=(7, 4.2))
        numeric = [k for k in self.keys if np.issubdtype(np.asarray(cols[k]).dtype, np.number)]
        if len(numeric) >= 2:
            a, b = numeric[0], numeric[1]
            xs, ys = sorted(set(cols[a].tolist())), sorted(set(cols[b].tolist()))
            grid = np.full((len(ys), len(xs)), np.nan)
            for i, yv in enumerate(ys):
                for j, xv in enumerate(xs):
                    sel = (cols[a] == xv) & (cols[b] == yv)
                    if sel.any() and np.isfinite(y[sel]).any():
                        grid[i, j] = np.nanmean(y[sel])
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis",
                           extent=(-0.5, len(xs) - 0.5, -0.5, len(ys) - 0.5))
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], rotation=45)
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            fig.colorbar(im, ax=ax, label=f"{metric}, mean over seeds")
        else:
            key = numeric[0] if numeric else (self.keys[0] if self.keys else "seed")
            x = cols[key].astype(float) if key in cols else cols["seed"].astype(float)
            xs = sorted(set(x.tolist()))
            mean = [np.nanmean(y[x == v]) if np.isfinite(y[x == v]).any() else np.nan for v in xs]
            lo = [np.nanmin(y[x == v]) if np.isfinite(y[x == v]).any() else np.nan for v in xs]
            hi = [np.nanmax(y[x == v]) if np.isfinite(y[x == v]).any() else np.nan for v in xs]
            ax.fill_between(xs, lo, hi, alpha=0.25, label="smallest to largest over seeds")
            ax.plot(xs, mean, marker="o", label="mean over seeds")
            ax.scatter(x, y, s=8, color="k", alpha=0.4, label="each run")
            ax.set_xlabel(key)
            ax.set_ylabel(metric)
            ax.legend(fontsize=8)
        ax.set_title(f"experiment {self.id}: {len(self.rows)} runs in {self.wall_s:.1f} s")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


class _Bar:
    """Runs done of total, one line on standard error."""

    def __init__(self, total: int):
        self.total, self.shown = total, -1

    def update(self, info: Mapping[str, Any]) -> None:
        done = int(info["runs_done"])
        pct = int(100 * done / self.total) if self.total else 100
        if pct != self.shown:
            self.shown = pct
            filled = pct * 30 // 100
            rate = float(info.get("vehicle_steps_per_second") or 0.0)
            sys.stderr.write(f"\rexperiment {info['id']}  [{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total} runs"
                             f"  {rate / 1e6:.1f} M vehicle-steps/s")
            sys.stderr.flush()

    def finish(self) -> None:
        sys.stderr.write("\n")


def run_experiment(client: "Client", base: Mapping[str, Any], vary: Optional[Mapping[str, Any]] = None,
                   seeds: Union[int, Sequence[int]] = 1, until: Optional[float] = None, settle_below: Optional[float] = None,
                   settle_for: Optional[float] = None, stop_when_settled: bool = False, name: Optional[str] = None,
                   progress: bool = False, poll: float = 0.1, timeout: Optional[float] = None) -> Experiment:
    """Starts an experiment and waits for it; see :meth:`Client.experiment`."""
    body: Dict[str, Any] = {"base": dict(base), "vary": dict(vary or {}),
                            "seeds": seeds if isinstance(seeds, int) else [int(s) for s in seeds]}
    if until is not None:
        body["until"] = until
    if settle_below is not None or settle_for is not None:
        body["settle"] = {"below": 0.1 if settle_below is None else settle_below, "for": 1.0 if settle_for is None else settle_for}
    if stop_when_settled:
        body["stop_when_settled"] = True
    if name is not None:
        body["name"] = name
    info = client.request("POST", "v1/experiments", body)
    eid = info["id"]
    bar = _Bar(int(info["runs"])) if progress else None
    give_up = None if timeout is None else time.monotonic() + timeout
    try:
        while info["status"] == "running":
            if give_up is not None and time.monotonic() > give_up:
                client.request("DELETE", f"v1/experiments/{eid}")
                raise TimeoutError(f"experiment {eid} did not finish within {timeout} s; cancelled")
            time.sleep(poll)
            info = client.request("GET", f"v1/experiments/{eid}")
            if bar:
                bar.update(info)
    except KeyboardInterrupt:
        client.request("DELETE", f"v1/experiments/{eid}")
        raise
    finally:
        if bar:
            bar.finish()
    results = client.request("GET", f"v1/experiments/{eid}/results")
    return Experiment(client=client, id=eid, keys=list(results["experiment"]["vary"]), rows=results["runs"],
                      groups=results["groups"], info=results["experiment"])
