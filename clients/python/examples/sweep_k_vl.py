"""A sweep: k_VL (the pull towards the leader) over ten values x five seeds
on the Fig. 6 diamond, as fifty paused sessions advanced side by side. A
table (CSV) of settle time, final error, smallest clearance and contacts,
and a plot.

    python examples/sweep_k_vl.py [--url URL] [--values 10] [--seeds 5] [--until 150]
"""

import argparse

import numpy as np

from formation_client import Client, sweep

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--url")
p.add_argument("--values", type=int, default=10, help="how many k_VL values, 0.002 to 0.05 (log-spaced)")
p.add_argument("--seeds", type=int, default=5)
p.add_argument("--until", type=float, default=150.0)
p.add_argument("--csv", default="sweep_k_vl.csv")
p.add_argument("--plot", default="sweep_k_vl.png")
a = p.parse_args()

values = [float(v) for v in np.geomspace(0.002, 0.05, a.values)]
with Client(a.url) as c:
    r = sweep(c, "paper-fig6-diamond", {"k_vl": values}, seeds=range(1, a.seeds + 1), until=a.until, settle_below=0.1)
r.to_csv(a.csv)
r.plot(a.plot)
print(f"{len(r.rows)} runs in {r.wall_s:.1f} s; {a.csv}, {a.plot}")
for v in values:
    rows = [x for x in r.rows if x["k_vl"] == v]
    settled = [x["settle_time"] for x in rows if x["settle_time"] is not None]
    print(f"k_vl {v:.4f}: final error {np.mean([x['final_error'] for x in rows]):.4f} (mean of {len(rows)}), "
          f"settled {len(settled)}/{len(rows)}" + (f", after {np.mean(settled):.1f} s on average" if settled else ""))
