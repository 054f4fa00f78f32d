"""The examples run as a user would run them (shortened), and do what they say."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

from conftest import Server

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(server: Server, name: str, *args: str, cwd: Path) -> str:
    r = subprocess.run([sys.executable, str(EXAMPLES / name), "--url", server.url, *args], capture_output=True, text=True, timeout=300, cwd=cwd)
    assert r.returncode == 0, (name, r.stdout, r.stderr)
    return r.stdout


def test_fig6_is_reproduced(server: Server, tmp_path: Path) -> None:
    out = run(server, "fig6_diamond.py", "--until", "150", "--out", "fig6.png", cwd=tmp_path)
    # The paper's claim: the diamond forms (the error falls by orders of magnitude).
    start, end = (float(x) for x in (out.split("error max ")[1].split()[0], out.split("-> ")[1].split()[0]))
    assert end < start / 100, out
    assert (tmp_path / "fig6.png").stat().st_size > 20_000


def test_the_sweep_example(server: Server, tmp_path: Path) -> None:
    out = run(server, "sweep_k_vl.py", "--values", "3", "--seeds", "2", "--until", "20", cwd=tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "sweep_k_vl.csv")))
    assert len(rows) == 6 and "6 runs" in out
    assert (tmp_path / "sweep_k_vl.png").stat().st_size > 20_000


def test_teleop_and_record(server: Server, tmp_path: Path) -> None:
    out = run(server, "teleop_and_record.py", "--side", "0.5", "--out", "drive.mcap", cwd=tmp_path)
    data = (tmp_path / "drive.mcap").read_bytes()
    assert data[:8] == b"\x89MCAP0\r\n" and data[-8:] == b"\x89MCAP0\r\n", out
    assert out.count("side (") == 4


def test_the_imperfect_sweeps_example(server: Server, tmp_path: Path) -> None:
    out = run(server, "imperfect_sweeps.py", "--quick", "--seeds", "2", "--until", "30", "--presets", "paper-fig8b-triangle", cwd=tmp_path)
    # Its three tables, each a row per value swept, and the prediction.
    assert out.count("| final max error, median (p90) |") == 3, out
    loss_rows = [line for line in out.splitlines() if line.startswith("| 0% ") or line.startswith("| 30% ") or line.startswith("| 60% ")]
    assert len(loss_rows) == 3, out
    assert all(" 2/2 " in r or " 0/2 " in r or " 1/2 " in r for r in loss_rows), loss_rows
    assert "ρ = 0.99" in out and "predicted (ρ ≥ 1): none" in out, out
