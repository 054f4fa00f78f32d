"""Teleoperate and record: a recorded session whose leader is driven by
velocity commands over the WebSocket (a square, as a person at the keys
would), then ended, and its MCAP recording downloaded for Foxglove.

    python examples/teleop_and_record.py [--url URL] [--side 4] [--out drive.mcap]
"""

import argparse
import time

from formation_client import Client

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--url")
p.add_argument("--side", type=float, default=4.0, help="wall seconds per side of the square")
p.add_argument("--out", default="drive.mcap")
a = p.parse_args()

with Client(a.url) as c:
    s = c.create("paper-fig10-passage", real_time_factor=4, record=True, name="teleop and record")
    with s.stream(rate_hz=10) as live:
        speed = (live.description or {}).get("leader_limits", {}).get("max_speed", 1.0)
        for vx, vy in [(1, 0), (0, 1), (-1, 0), (0, -1)]:
            end = time.monotonic() + a.side
            while time.monotonic() < end:
                tick = live.velocity(vx * speed, vy * speed)  # again and again, like a held key
                time.sleep(0.05)
            leader = live.next().leader.position
            print(f"side ({vx:+d}, {vy:+d}) done at tick {tick}, the leader at ({leader.x:.2f}, {leader.y:.2f})")
        live.hold()
    sid = s.id
    s.delete()  # ends the session and finishes its recording
    for _ in range(100):
        rec = next((r for r in c.recordings() if r.session == sid and r.state == "finished"), None)
        if rec:
            break
        time.sleep(0.1)
    else:
        raise SystemExit("the recording did not finish")
    path = c.download(rec.name, a.out)
print(f"wrote {path} ({rec.size / 1e6:.2f} MB, {rec.duration_s:.1f} s): open it in Foxglove")
