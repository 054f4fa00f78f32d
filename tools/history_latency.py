"""How long a past state takes over the API: a session advanced through an
hour at 50 Hz, then GET .../state?tick=T for ticks spread over its history.

    python3 tools/history_latency.py --url http://127.0.0.1:8080 --vehicles 12

Needs the Python client (pip install ./clients/python). Prints the
history's keyframes and memory, and the latency's median, p95 and max.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time

from formation_client import Client


def circle(n: int, rate_hz: float) -> dict:
    """A circle of n vehicles two units apart, each linked to the leader and
    its two neighbours, at rest in place: the load tool's kind of session."""
    r = max(5.0, 2.0 * n / (2 * math.pi))
    pts = [(r * math.cos(2 * math.pi * i / n), r * math.sin(2 * math.pi * i / n)) for i in range(n)]
    vehicles = [{"x": x, "y": y, "theta": 0.0, "speed": 0.0, "omega": 0.0} for x, y in pts]
    links = []
    for i, (x, y) in enumerate(pts):
        ns = []
        for j in ((i - 1) % n, (i + 1) % n):
            ns.append({"index": j, "offset": {"x": pts[j][0] - x, "y": pts[j][1] - y}})
        links.append({"leader_offset": {"x": -x, "y": -y}, "neighbours": ns})
    return {"vehicles": vehicles, "formation": {"vehicles": links}, "rate_hz": rate_hz, "paused": True, "record": False,
            "leader": {"position": {"x": 0.0, "y": 0.0}, "mode": {"mode": "path", "waypoints": [{"x": 0, "y": 0}, {"x": 200, "y": 0}, {"x": 200, "y": 200}], "speed": 0.5, "looping": True}}}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--url", required=True)
    p.add_argument("--vehicles", type=int, default=12)
    p.add_argument("--seconds", type=float, default=3600.0, help="sim time of history (default an hour)")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--samples", type=int, default=100)
    a = p.parse_args()
    c = Client(a.url)
    s = c.create(spec=circle(a.vehicles, a.rate_hz))
    steps = int(a.seconds * a.rate_hz)
    t = time.perf_counter()
    done = 0
    while done < steps:
        n = min(500_000, steps - done)
        s.advance(steps=n)
        done += n
        # A command now and then, as a user's would be.
        s.go_to(random.uniform(-50, 50), random.uniform(-50, 50))
    print(f"advanced {steps} steps of {a.vehicles} vehicles in {time.perf_counter() - t:.1f} s")
    h = s.history()
    print(f"history: ticks {h.first_tick}..{h.last_tick}, a keyframe every {h.keyframe_every}, {len(h.keyframes)} kept, "
          f"{h.bytes / 1e6:.2f} MB of {h.budget_bytes / 1e6:.0f} MB, {h.keyframes_thinned} thinned, {h.keyframes_dropped} dropped")
    rng = random.Random(1)
    ticks = [rng.randint(h.first_tick, h.last_tick) for _ in range(a.samples)]
    times = []
    for tick in ticks:
        # The request and its JSON, not the client's models of it.
        t = time.perf_counter()
        st = c.request("GET", f"v1/sessions/{s.id}/state", params={"tick": tick})
        times.append((time.perf_counter() - t) * 1e3)
        assert st["tick"] == tick
    times.sort()
    print(f"state?tick over {len(times)} ticks: median {statistics.median(times):.1f} ms, p95 {times[int(0.95 * len(times)) - 1]:.1f} ms, max {times[-1]:.1f} ms")
    s.delete()


if __name__ == "__main__":
    main()
