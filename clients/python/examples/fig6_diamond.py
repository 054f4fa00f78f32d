"""The paper's Fig. 6-7 reproduced: four vehicles from random starts form a
diamond around a fixed leader. Runs the preset as a paused session, takes
its whole trajectory, and plots the paths and the formation error.

    python examples/fig6_diamond.py [--url URL] [--seed 1] [--until 150] [--out fig6.png]
"""

import argparse

from formation_client import Client
from formation_client.plot import figure

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--url", help="the server (default $FORMATION_URL or http://127.0.0.1:8080)")
p.add_argument("--seed", type=int, default=1)
p.add_argument("--until", type=float, default=150.0, help="sim seconds (the paper's figure: 150)")
p.add_argument("--out", default="fig6.png")
a = p.parse_args()

with Client(a.url) as c:
    s = c.create("paper-fig6-diamond", seed=a.seed, paused=True, record=False)
    try:
        t = s.trajectory(a.until)
        figure(t, a.out, obstacles=s.obstacles(), title=f"Fig. 6: the diamond, seed {a.seed}")
    finally:
        s.delete()

print(f"error max {t.error_max[0]:.2f} at t = 0 -> {t.error_max[-1]:.3g} at t = {t.times[-1]:.0f} s; wrote {a.out}")
