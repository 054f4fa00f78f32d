#!/usr/bin/env python3
"""Prints criterion's step results as vehicle-steps per second (a table for the README)."""
import json, pathlib, sys

root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "target/criterion/step")
rows = {}
for est in root.glob("obstacles-*/*/new/estimates.json"):
    obstacles = int(est.parts[-4].split("-")[1])
    n = int(est.parts[-3])
    mean_ns = json.loads(est.read_text())["mean"]["point_estimate"]
    rows[(obstacles, n)] = n / mean_ns * 1e3  # million vehicle-steps per second
ns = sorted({n for _, n in rows})
print("| obstacles | " + " | ".join(f"N = {n:,}" for n in ns) + " |")
print("|---|" + "---|" * len(ns))
for o in sorted({o for o, _ in rows}):
    print(f"| {o:,} | " + " | ".join(f"{rows.get((o, n), float('nan')):.2f} M/s" for n in ns) + " |")
