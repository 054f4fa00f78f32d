"""What the Python client delivers, measured against a running server (a
measurement, not a test; docs/python.md has the figures):

- states a second a stream hands to Python, as State objects, for 12 and
  1,000 vehicles: at 25 Hz, and asked for 1,000 Hz from a session ticking
  1,000 times a second;
- a 50-run sweep (k_VL, ten values x five seeds, the Fig. 6 diamond, 150 s
  each) side by side, and the same 50 runs one after another; and the same
  on the Fig. 10 passage (12 vehicles, 600 s each), which has more to step.

    python bench.py [--url URL] [--seconds 10] [--skip-sweep]
"""

import argparse
import math
import time

from formation_client import Client, sweep


def circle(n: int, rate_hz: float, rtf: float) -> dict:
    r = max(10.0, n / 6)
    vehicles, places = [], []
    for i in range(n):
        a, b = 2 * math.pi * i / n, 2 * math.pi * ((i + 1) % n) / n
        vehicles.append({"x": r * math.cos(a) + 2, "y": r * math.sin(a) - 1, "theta": 0})
        places.append({"leader_offset": {"x": r * math.cos(a), "y": r * math.sin(a)},
                       "neighbours": [{"index": (i + 1) % n, "offset": {"x": r * (math.cos(a) - math.cos(b)), "y": r * (math.sin(a) - math.sin(b))}}]})
    return {"vehicles": vehicles, "formation": {"vehicles": places}, "rate_hz": rate_hz, "real_time_factor": rtf, "record": False}


def stream_rate(c: Client, n: int, ask_hz: float, seconds: float) -> dict:
    s = c.create(spec=circle(n, 100, 10) if ask_hz > 100 else circle(n, 25, 1))
    try:
        with s.stream(rate_hz=ask_hz) as live:
            live.next(timeout=10)
            got = skipped = 0
            start = time.monotonic()
            while time.monotonic() - start < seconds:
                st = live.next(timeout=10)
                got += 1
                skipped += st.skipped
            wall = time.monotonic() - start
        return {"vehicles": n, "asked_hz": ask_hz, "states_per_s": round(got / wall, 1), "skipped_per_s": round(skipped / wall, 1)}
    finally:
        s.delete()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url")
    p.add_argument("--seconds", type=float, default=10)
    p.add_argument("--skip-sweep", action="store_true")
    a = p.parse_args()
    with Client(a.url) as c:
        for n in (12, 1000):
            for hz in (25, 1000):
                print(stream_rate(c, n, hz, a.seconds), flush=True)
        if not a.skip_sweep:
            values = [0.002 * (25 ** (i / 9)) for i in range(10)]
            side = sweep(c, "paper-fig6-diamond", {"k_vl": values}, seeds=range(1, 6), until=150)
            print({"sweep": "side by side", "runs": len(side.rows), "wall_s": round(side.wall_s, 2)}, flush=True)
            one = sweep(c, "paper-fig6-diamond", {"k_vl": values}, seeds=range(1, 6), until=150, parallel=1)
            print({"sweep": "one after another", "runs": len(one.rows), "wall_s": round(one.wall_s, 2), "speed_up": round(one.wall_s / side.wall_s, 2)}, flush=True)
            same = all(abs(x["final_error"] - y["final_error"]) < 1e-12 for x, y in zip(side.rows, one.rows))
            print({"same_results": same})
            # Runs with more to step: the Fig. 10 passage, 12 vehicles, 600 s each.
            for parallel in (None, 1):
                r = sweep(c, "paper-fig10-passage", {"k_vl": values}, seeds=range(1, 6), until=600, parallel=parallel)
                print({"sweep": "fig10, " + ("side by side" if parallel is None else "one after another"), "runs": len(r.rows), "wall_s": round(r.wall_s, 2)}, flush=True)


if __name__ == "__main__":
    main()
