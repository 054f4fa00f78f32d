"""Every `formation` subcommand, run as a user would (the installed
command, or `python -m formation_client.cli`), against a real server."""

from __future__ import annotations

import csv
import io
import os
import pty
import select
import shutil
import subprocess
import sys
import time
from typing import List

import pytest

from formation_client import Client
from conftest import Server, wait_for

COMMAND = [shutil.which("formation")] if shutil.which("formation") else [sys.executable, "-m", "formation_client.cli"]


def formation(server: Server, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([*COMMAND, *args], capture_output=True, text=True, timeout=120, env={**os.environ, "FORMATION_URL": server.url})
    if check:
        assert r.returncode == 0, (args, r.stdout, r.stderr)
    return r


def test_help_for_every_subcommand(server: Server) -> None:
    top = formation(server, "--help").stdout
    subcommands = ["presets", "sessions", "create", "fork", "rm", "watch", "teleop", "plot", "recordings", "download", "sweep"]
    for name in subcommands:
        assert name in top
        out = formation(server, name, "--help").stdout
        assert "--url" in out and "--token" in out, name


def test_presets_sessions_create_and_rm(server: Server, client: Client) -> None:
    assert "paper-fig6-diamond" in formation(server, "presets").stdout
    out = formation(server, "create", "paper-fig6-diamond", "--set", "seed=4", "--set", "k_vl=0.02", "--set", "paused=true", "--set", "name=from the cli").stdout
    assert out.startswith("session ") and "ws://" in out
    sid = int(out.split()[1].rstrip(":"))
    info = client.session(sid).info()
    assert (info.status, info.name) == ("paused", "from the cli")
    assert client.session(sid).gains()["k_vl"] == 0.02
    listed = formation(server, "sessions").stdout
    assert "from the cli" in listed and "paused" in listed
    quiet = formation(server, "create", "paper-fig8b-triangle", "-q").stdout.strip()
    assert quiet.isdigit()
    formation(server, "rm", str(sid), quiet)
    assert {sid, int(quiet)}.isdisjoint({s.id for s in client.sessions()})
    # --url after the command, too.
    assert "paper-fig6-diamond" in subprocess.run([*COMMAND, "presets", "--url", server.url], capture_output=True, text=True, timeout=60).stdout


def test_fork_a_session_at_a_past_tick(server: Server, client: Client) -> None:
    s = client.create("paper-fig6-diamond", paused=True, record=False)
    s.advance(steps=100)
    out = formation(server, "fork", str(s.id), "50", "--gain", "k_vl=0.03", "--name", "stiffer", "--paused", "true").stdout
    assert out.startswith("session ") and f"a fork of {s.id} at tick 50" in out
    fid = int(out.split()[1].rstrip(":"))
    f = client.session(fid)
    assert (f.info().name, f.info().tick, f.gains()["k_vl"]) == ("stiffer", 50, 0.03)
    r = formation(server, "fork", str(s.id), "500", check=False)
    assert r.returncode != 0 and "tick" in r.stderr


def test_bad_input_says_which_field(server: Server) -> None:
    r = formation(server, "create", "paper-fig6-diamond", "--set", "rate_hz=-1", check=False)
    assert r.returncode == 1 and "rate_hz" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = formation(server, "create", "nope", check=False)
    assert r.returncode == 1 and "preset" in r.stderr
    r = formation(server, "rm", "424242", check=False)
    assert r.returncode == 1 and "424242" in r.stderr, r.stderr
    r = formation(server, "create", "paper-fig6-diamond", "--set", "novalue", check=False)
    assert r.returncode != 0 and "key=value" in r.stderr
    r = subprocess.run([*COMMAND, "sessions", "--url", "http://127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "127.0.0.1:9" in r.stderr and "Traceback" not in r.stderr


def test_watch_prints_and_redraws(server: Server, client: Client) -> None:
    s = client.create("paper-fig6-diamond", rate_hz=20, record=False)
    out = formation(server, "watch", str(s.id), "--frames", "3", "--plain").stdout.splitlines()
    assert len(out) == 3 and all("formation error" in l and "leader" in l for l in out), out
    ticks = [int(l.split()[1]) for l in out]
    assert ticks == sorted(ticks) and len(set(ticks)) == 3
    # In a terminal it redraws in place.
    text = run_in_pty([*COMMAND, "--url", server.url, "watch", str(s.id), "--frames", "2"], keys=b"", seconds=10)
    assert text.count("\x1b[H\x1b[2J") == 2 and "sim time" in text and "clearance" in text, text
    s.delete()


def run_in_pty(cmd: List[str], keys: bytes, seconds: float) -> str:
    master, slave = pty.openpty()
    p = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    out = b""
    if keys:
        os.write(master, keys)
    end = time.monotonic() + seconds
    while time.monotonic() < end and p.poll() is None:
        r, _, _ = select.select([master], [], [], 0.1)
        if r:
            try:
                out += os.read(master, 65536)
            except OSError:
                break
    p.wait(10)
    os.close(master)
    return out.decode(errors="replace")


def test_teleop_in_a_terminal_drives_and_stops(server: Server, client: Client) -> None:
    s = client.create("paper-fig6-diamond", rate_hz=20, record=False)
    master, slave = pty.openpty()
    p = subprocess.Popen([*COMMAND, "--url", server.url, "teleop", str(s.id), "--speed", "0.5"], stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    output = bytearray()

    def pump(seconds: float, key: bytes = b"", until=None, every: float = 0.03) -> bool:
        """Keeps the terminal read (and ``key`` repeating) for ``seconds``,
        or until ``until()`` holds; whether it did."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if key:
                os.write(master, key)
            r, _, _ = select.select([master], [], [], every)
            if r:
                output.extend(os.read(master, 65536))
            if until is not None and until():
                return True
        return until is None

    mode = lambda: s.leader().mode  # noqa: E731
    try:
        assert pump(20, until=lambda: b"arrows/WASD" in output), bytes(output)  # it connects and says how
        # The right arrow held: the terminal repeats it every 30 ms.
        x0 = s.leader().position.x
        assert pump(10, b"\x1b[C", until=lambda: mode()["mode"] == "velocity"), mode()
        pump(0.6, b"\x1b[C")
        assert s.leader().position.x > x0 + 0.05, (x0, s.leader())  # it moved right
        m = mode()
        assert m["mode"] == "velocity" and m["velocity"]["x"] > 0 and m["velocity"]["y"] == 0, m
        speed = m["velocity"]["x"]
        # Let go: it holds.
        assert pump(5, until=lambda: mode() == {"mode": "hold"}), mode()
        # Faster, then up with W: the speed grew by a tenth of max_speed.
        pump(0.2, b"+")
        assert pump(10, b"w", until=lambda: mode().get("velocity", {}).get("y", 0) > speed), mode()
        m = mode()
        assert m["mode"] == "velocity" and abs(m["velocity"]["x"]) < 1e-12, m
        # Space stops at once, even with the key still coming.
        os.write(master, b" ")
        assert pump(5, until=lambda: mode() == {"mode": "hold"}), mode()
        os.write(master, b"q")
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
        os.close(master)
    # A teleop killed while driving: the server's dead-man stops the leader.
    master, slave = pty.openpty()
    output.clear()
    p = subprocess.Popen([*COMMAND, "--url", server.url, "teleop", str(s.id)], stdin=slave, stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    try:
        assert pump(20, until=lambda: b"arrows/WASD" in output), bytes(output)
        assert pump(10, b"\x1b[D", until=lambda: mode()["mode"] == "velocity"), mode()
        p.kill()
        p.wait(10)
        # (The mode stays velocity; its dead-man brings the leader to rest.)
        stopped = wait_for(lambda: (lambda l: abs(l.velocity.x) < 1e-9 and abs(l.velocity.y) < 1e-9)(s.leader()), 10)
        assert stopped, s.leader()
    finally:
        os.close(master)
    # Without a terminal it says so.
    p = subprocess.Popen([*COMMAND, "--url", server.url, "teleop", str(s.id)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, err = p.communicate(timeout=30)
    assert p.returncode != 0 and b"needs a terminal" in err
    s.delete()


def test_plot_a_paused_and_a_running_session(server: Server, client: Client, tmp_path) -> None:
    s = client.create("paper-fig6-diamond", seed=1, paused=True, record=False)
    out = tmp_path / "fig6.png"
    text = formation(server, "plot", str(s.id), "--until", "20", "--out", str(out)).stdout
    assert "201 states" in text, text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert s.info().sim_time == pytest.approx(20.0)
    r = client.create("paper-fig6-diamond", real_time_factor=20, record=False)
    out2 = tmp_path / "running.png"
    formation(server, "plot", str(r.id), "--until", "10", "--out", str(out2))
    assert out2.stat().st_size > 20_000 and r.info().sim_time >= 10
    s.delete()
    r.delete()


def test_recordings_and_download(server: Server, client: Client, tmp_path) -> None:
    s = client.create("paper-fig6-diamond", real_time_factor=50, record=True)
    wait_for(lambda: s.info().sim_time > 10)
    sid = s.id
    s.delete()
    rec = wait_for(lambda: next((r for r in client.recordings() if r.session == sid and r.state == "finished"), None))
    listed = formation(server, "recordings").stdout
    assert rec.name in listed and "finished" in listed
    got = formation(server, "download", rec.name, "-o", str(tmp_path / "x.mcap"))
    assert (tmp_path / "x.mcap").stat().st_size == rec.size
    assert "100%" in got.stderr  # the progress bar
    r = formation(server, "download", "no-such.mcap", "-o", str(tmp_path), check=False)
    assert r.returncode == 1 and "no-such" in r.stderr


def test_a_sweep_of_twenty_sessions(server: Server, client: Client, tmp_path) -> None:
    table, figure = tmp_path / "sweep.csv", tmp_path / "sweep.png"
    before = {s.id for s in client.sessions()}
    r = formation(server, "sweep", "paper-fig6-diamond", "--vary", "k_vl=0.005,0.01,0.02,0.04", "--seeds", "5", "--until", "40",
                  "--csv", str(table), "--plot", str(figure))
    rows = list(csv.DictReader(io.StringIO(table.read_text())))
    assert len(rows) == 20 and set(rows[0]) == {"k_vl", "seed", "settle_time", "final_error", "final_error_rms", "min_clearance", "contacts"}
    assert {float(r["k_vl"]) for r in rows} == {0.005, 0.01, 0.02, 0.04} and {int(r["seed"]) for r in rows} == {1, 2, 3, 4, 5}
    # A stronger pull to the leader leaves a smaller error at 40 s, seed by seed.
    by = {(float(r["k_vl"]), int(r["seed"])): float(r["final_error"]) for r in rows}
    assert sum(by[(0.04, k)] < by[(0.005, k)] for k in range(1, 6)) >= 4, by
    assert figure.stat().st_size > 20_000 and "20 runs" in r.stderr
    assert {s.id for s in client.sessions()} == before  # cleaned up
    # To standard output without --csv.
    out = formation(server, "sweep", "paper-fig6-diamond", "--vary", "k_vl=0.01", "--until", "2").stdout
    assert out.splitlines()[0] == "k_vl,seed,settle_time,final_error,final_error_rms,min_clearance,contacts" and len(out.splitlines()) == 2


def test_teleop_rides_out_a_lost_connection() -> None:
    from conftest import free_port

    port = free_port()
    first = Server(listen=f"127.0.0.1:{port}")
    second = None
    master, slave = pty.openpty()
    p = None
    output = bytearray()

    def pump(seconds: float, key: bytes = b"", until=None) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if key:
                os.write(master, key)
            r, _, _ = select.select([master], [], [], 0.03)
            if r:
                output.extend(os.read(master, 65536))
            if until is not None and until():
                return True
        return until is None

    try:
        c = Client(first.url)
        s = c.create("paper-fig6-diamond", record=False)
        p = subprocess.Popen([*COMMAND, "--url", first.url, "teleop", str(s.id)], stdin=slave, stdout=slave, stderr=slave, close_fds=True)
        os.close(slave)
        assert pump(20, until=lambda: b"arrows/WASD" in output), bytes(output)
        assert pump(10, b"\x1b[C", until=lambda: s.leader().mode["mode"] == "velocity")
        first.stop()
        # Keys held while the server is gone: the command stays, and says why the leader holds.
        assert pump(10, b"\x1b[C", until=lambda: b"until the connection is back" in output), bytes(output[-400:])
        assert p.poll() is None
        second = Server(listen=f"127.0.0.1:{port}")
        t = Client(second.url).create("paper-fig6-diamond", record=False)
        assert t.id == s.id
        assert pump(20, b"\x1b[A", until=lambda: t.leader().mode.get("velocity", {}).get("y", 0) > 0), t.leader()
        os.write(master, b"q")
        assert p.wait(10) == 0
    finally:
        if p is not None and p.poll() is None:
            p.kill()
        os.close(master)
        first.stop()
        if second:
            second.stop()
