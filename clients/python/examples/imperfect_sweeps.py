"""What imperfect links and wheels do to the paper's formations: sweeps of
message loss, message delay and the wheels' speed limit on Fig. 8b and
Fig. 10, over many seeds each, as experiments on the server; the tables
of docs/paper.md in Markdown. And what the linearised model predicts for
delay: the step map's spectral radius, and the delay at which it reaches 1.

    python examples/imperfect_sweeps.py [--url URL] [--seeds 20] [--presets paper-fig8b-triangle,paper-fig10-passage]
"""

from __future__ import annotations

import argparse
import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from formation_client import Client

LOSS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
DELAY = [0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 20]
# Beyond the table's 0-20 steps, to find where the formation stops settling.
DELAY_BEYOND = [30, 40, 50, 60, 80, 100]
WHEELS = [4.0, 2.0, 1.0, 0.5, 0.3, 0.2, 0.15, 0.1]


def summary(rows: List[Dict[str, Any]]) -> Dict[str, Any]:
    """A group's figures: median final error, settled count and mean
    settling time of those that settled, mean contacts."""
    final = [r["final_error_max"] for r in rows]
    settled = [r["settling_time"] for r in rows if r["settling_time"] is not None]
    return {
        "n": len(rows),
        "final": float(np.median(final)),
        "final_p90": float(np.percentile(final, 90)),
        "settled": len(settled),
        "settling": float(np.mean(settled)) if settled else None,
        "contacts": float(np.mean([r["contacts"] for r in rows])),
    }


def sweep(c: Client, preset: str, params: Dict[str, Any], path: str, values: Sequence[float], seeds: int,
          until: Optional[float]) -> Dict[float, Dict[str, Any]]:
    e = c.experiment(preset=preset, spec={"params": params}, vary={path: list(values)}, seeds=seeds, until=until,
                     name=f"{path} on {preset}")
    out = {}
    for v in values:
        rows = [r for r in e.rows if r["values"][path] == v]
        out[v] = summary(rows)
    return out


def fmt(x: Optional[float], digits: int = 3) -> str:
    if x is None:
        return "–"
    if x == 0:
        return "0"
    if abs(x) < 1e-2 or abs(x) >= 1e4:
        return f"{x:.1e}"
    return f"{x:.{digits}g}"


def table(title: str, column: str, results: Dict[float, Dict[str, Any]], label=lambda v: f"{v:g}") -> str:
    lines = [f"**{title}**", "",
             f"| {column} | final max error, median (p90) | settled | settling time, mean of settled (s) | contacts, mean |",
             "|---|---|---|---|---|"]
    for v, s in results.items():
        lines.append(f"| {label(v)} | {fmt(s['final'])} ({fmt(s['final_p90'])}) | {s['settled']}/{s['n']} | "
                     f"{fmt(s['settling'], 4)} | {fmt(s['contacts'])} |")
    return "\n".join(lines)


def step_map(spec: Dict[str, Any], delay: int) -> np.ndarray:
    """The linearised step at rest, one axis (they do not mix). The control
    `u` of a step is computed at its start and held (docs/model.md), and
    the handle point follows `ẍ = u` exactly, so over a step `x' = x + v dt
    + u dt²/2`, `v' = v + u dt`, with `u = -K x - k_f v + k_IV Σ x_j` (the
    damping's slope at rest is `k_f`; no clip), `K` the vehicle's pull to
    its leader and neighbours and `x_j` its neighbours' positions as
    received `delay` steps ago. The leader holds still, so its own delayed
    position is a constant and drops out. State: every `x` and `v`, then the
    positions of the `delay` steps before."""
    g = spec["params"]["gains"]
    dt = 1.0 / spec["rate_hz"]
    vehicles = spec["formation"]["vehicles"]
    n = len(vehicles)
    k_vl, k_iv, k_f = g["k_vl"], g["k_iv"], g["k_f"]
    # u = Ux x + Uv v + C x_held
    Ux = np.zeros((n, n))
    C = np.zeros((n, n))
    for i, v in enumerate(vehicles):
        ties = v.get("neighbours") or []
        Ux[i, i] = -((k_vl if v.get("leader_offset") is not None else 0.0) + k_iv * len(ties))
        for nb in ties:
            C[i, nb["index"]] += k_iv
    Uv = -k_f * np.eye(n)
    I = np.eye(n)
    size = 2 * n + n * delay
    M = np.zeros((size, size))
    held = slice(0, n) if delay == 0 else slice(2 * n + n * (delay - 1), size)
    for rows, ax, av in ((slice(0, n), dt * dt / 2, None), (slice(n, 2 * n), dt, None)):
        M[rows, :n] += ax * Ux
        M[rows, n:2 * n] += ax * Uv
        M[rows, held] += ax * C
    M[:n, :n] += I
    M[:n, n:2 * n] += dt * I
    M[n:2 * n, n:2 * n] += I
    # The history shifts: the newest first.
    if delay > 0:
        M[2 * n: 3 * n, :n] = I
        for k in range(1, delay):
            M[2 * n + n * k: 2 * n + n * (k + 1), 2 * n + n * (k - 1): 2 * n + n * k] = I
    return M


def prediction(spec: Dict[str, Any], delays: Sequence[int]) -> Dict[int, float]:
    """The spectral radius of the step map for each delay."""
    return {d: float(max(abs(np.linalg.eigvals(step_map(spec, d))))) for d in delays}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--presets", default="paper-fig8b-triangle,paper-fig10-passage")
    p.add_argument("--until", type=float, help="sim seconds a run goes on (default: the preset's duration)")
    p.add_argument("--quick", action="store_true", help="a few values of each sweep (a check that it runs)")
    a = p.parse_args()
    loss, delay, wheels, beyond = (LOSS[::3], DELAY[::5], WHEELS[::3], DELAY_BEYOND[:1]) if a.quick else (LOSS, DELAY, WHEELS, DELAY_BEYOND)
    with Client(a.url) as c:
        for preset in a.presets.split(","):
            spec = c.preset(preset)
            dt = 1.0 / spec["rate_hz"]
            print(f"## {preset} ({a.seeds} seeds, dt = {dt} s)\n")
            r = sweep(c, preset, {"comm": {"loss": {"model": "bernoulli", "p": 0.0}}}, "params.comm.loss.p", loss, a.seeds, a.until)
            print(table("Bernoulli loss on every link", "loss", r, lambda v: f"{v:.0%}"), "\n")
            r = sweep(c, preset, {"comm": {"delay_steps": 0}}, "params.comm.delay_steps", [float(d) for d in delay + beyond], a.seeds, a.until)
            rho = prediction(spec, [int(d) for d in r])
            label = lambda v: f"{v:g} ({v * dt:g} s), ρ = {rho[int(v)]:.6f}"
            print(table("Delay on every link (steps; the linearised step map's spectral radius ρ)", "delay", r, label), "\n")
            unsettled = [d for d, s in r.items() if s["settled"] < s["n"]]
            unstable = [d for d, x in rho.items() if x >= 1.0]
            print(f"first delay where some run does not settle: {fmt(unsettled[0]) if unsettled else 'none up to ' + fmt(max(r))} steps; "
                  f"predicted (ρ ≥ 1): {unstable[0] if unstable else 'none up to ' + str(max(rho))}\n")
            slow = {d: -dt / math.log(x) if x < 1 else math.inf for d, x in rho.items()}
            print("predicted slowest time constant (s): " + ", ".join(f"{d}: {slow[d]:.1f}" for d in rho) + "\n")
            r = sweep(c, preset, {"actuation": {"max_wheel_speed": 4.0}}, "params.actuation.max_wheel_speed", wheels, a.seeds, a.until)
            print(table("Wheel speed limit (wheel base 0.5)", "max wheel speed", r), "\n")


if __name__ == "__main__":
    main()
