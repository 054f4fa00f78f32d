"""``formation``: the service from a terminal. ``formation --help`` lists
the commands; each has its own ``--help``. ``--url`` and ``--token``
default to ``$FORMATION_URL`` and ``$FORMATION_TOKEN``."""

from __future__ import annotations

import argparse
import json
import os
import select
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .client import Client, Session
from .errors import Disconnected, FormationError
from .experiment import spec_path, sweep, _set

TOP_LEVEL = {"seed", "rate_hz", "real_time_factor", "paused", "record", "name", "unthrottled"}


def _value(text: str) -> Any:
    """A ``--set`` value: JSON where it parses (numbers, true, lists...), else the text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def overrides(sets: Sequence[str]) -> Dict[str, Any]:
    """``key=value`` pairs as a spec: top-level keys as they are, a gain or
    a leader limit under ``params``, dotted keys along their path."""
    spec: Dict[str, Any] = {}
    for item in sets:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"formation: --set takes key=value, got {item!r}")
        _set(spec, [key] if key in TOP_LEVEL else spec_path(key), _value(text))
    return spec


def _table(rows: List[List[Any]], header: List[str]) -> str:
    cells = [header] + [["–" if c is None else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells)


def _f(x: Optional[float], digits: int = 3) -> Optional[str]:
    return None if x is None else f"{x:.{digits}f}"


# -- the commands ------------------------------------------------------------


def cmd_presets(c: Client, a: argparse.Namespace) -> None:
    print(_table([[p.name, f"{p.duration:g}", p.description] for p in c.presets()], ["name", "duration s", "description"]))


def cmd_sessions(c: Client, a: argparse.Namespace) -> None:
    rows = [[s.id, s.name or s.preset or "", s.status, s.vehicles, f"{s.rate_hz:g}", f"{s.real_time_factor:g}", s.tick, f"{s.sim_time:.1f}",
             _f(s.metrics.formation_error_max), _f(s.metrics.min_clearance, 2), s.clients] for s in c.sessions()]
    print(_table(rows, ["id", "name", "status", "vehicles", "rate Hz", "× real time", "tick", "sim s", "error max", "clearance", "clients"]))


def cmd_create(c: Client, a: argparse.Namespace) -> None:
    spec = overrides(a.set or [])
    if a.spec:
        with open(a.spec) as f:
            spec = {**json.load(f), **spec}
    s = c.create(preset=a.preset, spec=spec)
    info = s.last_info
    assert info is not None
    ws, foxglove = (c.ws_url(link).split("?access_token")[0] for link in (info.links.ws, info.links.foxglove))
    print(info.id if a.quiet else f"session {info.id}: {info.status}, {info.vehicles} vehicles at {info.rate_hz:g} Hz × {info.real_time_factor:g}\n  ws       {ws}\n  foxglove {foxglove}")


def cmd_fork(c: Client, a: argparse.Namespace) -> None:
    changes: Dict[str, Any] = {}
    if a.name:
        changes["name"] = a.name
    if a.paused is not None:
        changes["paused"] = a.paused == "true"
    gains: Dict[str, Any] = {}
    for item in a.gain or []:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"formation: --gain takes key=value, got {item!r}")
        gains[key] = _value(text)
    if gains:
        changes["gains"] = gains
    if a.move:
        changes["obstacles"] = {"move": [{"id": int(i), "by": {"x": float(dx), "y": float(dy)}} for i, dx, dy in a.move]}
    f = Session(c, a.id).fork(a.tick, **changes)
    info = f.last_info
    assert info is not None
    print(info.id if a.quiet else f"session {info.id}: a fork of {a.id} at tick {a.tick}, {info.status}")


def cmd_rm(c: Client, a: argparse.Namespace) -> None:
    for id in a.ids:
        c.delete(id)
        print(f"deleted session {id}")


def _leader_text(l: Any) -> str:
    mode = l.mode.get("mode", "?")
    extra = ""
    if mode == "go_to":
        extra = f" → ({l.mode['target']['x']:.2f}, {l.mode['target']['y']:.2f})"
    elif mode == "velocity":
        extra = f" ({l.mode['velocity']['x']:.2f}, {l.mode['velocity']['y']:.2f})"
    elif mode == "path":
        extra = f" {len(l.mode['waypoints'])} waypoints{' looping' if l.mode.get('looping') else ''}"
    return f"({l.position.x:.2f}, {l.position.y:.2f}) {mode}{extra}{' arrived' if l.arrived else ''}"


def cmd_watch(c: Client, a: argparse.Namespace) -> None:
    s = Session(c, a.id)
    info = s.info()
    out = sys.stdout
    seen = 0
    with s.stream(rate_hz=a.rate) as live:
        try:
            for st in live:
                m = st.metrics
                lines = [
                    f"session {a.id}  {info.name or info.preset or ''}  [{live.status}{', paused' if st.paused else ''}]",
                    f"tick {st.tick}   sim time {st.sim_time:.2f} s   vehicles {len(st.vehicles)}",
                    f"formation error  max {m.formation_error_max:.4f}   rms {m.formation_error_rms:.4f}",
                    f"clearance  now {_f(m.min_clearance, 3) or '– (nothing in range)'}   smallest {_f(m.min_clearance_run, 3) or '–'}",
                    f"contacts {m.contacts}   faulted {m.faulted}",
                    f"leader {_leader_text(st.leader)}",
                    f"frames skipped {st.skipped}   reconnects {live.reconnects}",
                ]
                if out.isatty() and not a.plain:
                    out.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
                else:
                    out.write(" | ".join(lines[1:6]) + "\n")
                out.flush()
                seen += 1
                if a.frames and seen >= a.frames:
                    break
        except KeyboardInterrupt:
            pass


class Keys:
    """Keys from a terminal in cbreak mode: arrows, WASD, +/-, space, q."""

    ARROWS = {"\x1b[A": "up", "\x1b[B": "down", "\x1b[C": "right", "\x1b[D": "left", "\x1bOA": "up", "\x1bOB": "down", "\x1bOC": "right", "\x1bOD": "left"}
    LETTERS = {"w": "up", "s": "down", "d": "right", "a": "left", "+": "faster", "=": "faster", "-": "slower", "_": "slower", " ": "stop", "q": "quit", "\x03": "quit", "\x04": "quit"}

    def __init__(self, fd: int):
        self.fd = fd
        self.buffer = ""

    def read(self, timeout: float) -> List[str]:
        r, _, _ = select.select([self.fd], [], [], timeout)
        if not r:
            return []
        data = os.read(self.fd, 1024).decode(errors="ignore")
        if not data:
            return ["quit"]
        self.buffer += data
        keys = []
        while self.buffer:
            for seq, name in self.ARROWS.items():
                if self.buffer.startswith(seq):
                    keys.append(name)
                    self.buffer = self.buffer[len(seq):]
                    break
            else:
                if self.buffer[0] == "\x1b" and len(self.buffer) < 3:
                    break  # the rest of an arrow is on its way
                k = self.LETTERS.get(self.buffer[0].lower() if self.buffer[0] not in "+=-_" else self.buffer[0])
                if k:
                    keys.append(k)
                self.buffer = self.buffer[1:]
        return keys


DIRECTIONS = {"up": (0.0, 1.0), "down": (0.0, -1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}


def cmd_teleop(c: Client, a: argparse.Namespace) -> None:
    """Terminals send no key releases, only a key's repeats while it is
    held: a direction counts as held until its repeats stop (``--release``
    seconds after the last, longer after the first while the terminal
    waits before repeating)."""
    import termios
    import tty

    s = Session(c, a.id)
    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        raise SystemExit("formation teleop: needs a terminal (its keys drive the leader)")
    with s.stream(rate_hz=5) as live:
        d = live.description or {}
        max_speed = float(d.get("leader_limits", {}).get("max_speed") or 1.0)
        timeout = float(d.get("leader_limits", {}).get("teleop_timeout") or 0.5)
        rtf = float(d.get("session", {}).get("real_time_factor") or 1.0)
        # Again well before the server's dead-man (sim time) runs out.
        every = max(0.02, min(0.2, 0.4 * timeout / rtf))
        fraction = min(1.0, max(0.1, a.speed))
        held: Dict[str, float] = {}
        first: Dict[str, float] = {}
        driving = False
        sent_at = 0.0
        old = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        out = sys.stdout

        def show(text: str) -> None:
            out.write("\r\x1b[2K" + text)
            out.flush()

        show(f"arrows/WASD drive, +/- speed, space stops, q quits · speed {fraction * max_speed:.2f} of {max_speed:g}")
        try:
            keys = Keys(fd)
            while True:
                now = time.monotonic()
                for k in keys.read(0.02):
                    if k == "quit":
                        return
                    if k == "stop":
                        held.clear()
                    elif k in ("faster", "slower"):
                        fraction = min(1.0, max(0.1, round(fraction + (0.1 if k == "faster" else -0.1), 2)))
                        sent_at = 0.0
                    else:
                        if k not in held:
                            first[k] = now
                        held[k] = now
                now = time.monotonic()
                for k in list(held):
                    # Before the repeats start a key waits `--repeat-delay`; then they come every few ms.
                    grace = a.repeat_delay if held[k] - first[k] < 1e-3 else a.release
                    if now - held[k] > grace:
                        del held[k]
                vx = sum(DIRECTIONS[k][0] for k in held)
                vy = sum(DIRECTIONS[k][1] for k in held)
                try:
                    if vx or vy:
                        n = max(1.0, float(np.hypot(vx, vy)))
                        v = (vx / n * fraction * max_speed, vy / n * fraction * max_speed)
                        if now - sent_at >= every:
                            sent_at = now
                            live.velocity(*v)
                            driving = True
                            show(f"driving ({v[0]:+.2f}, {v[1]:+.2f}) · speed {fraction * max_speed:.2f} · {live.status}")
                    elif driving:
                        live.hold()
                        driving = False
                        show(f"holding · speed {fraction * max_speed:.2f} · {live.status}")
                except Disconnected:
                    # The server's dead-man holds the leader meanwhile; the
                    # stream reconnects by itself (or has ended, and says so).
                    driving = False
                    if live.status == "closed":
                        raise
                    show(f"{live.status}: the leader holds (the server's dead-man) until the connection is back")
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)
            try:
                live.hold()
            except FormationError:
                pass  # the server's dead-man stops it anyway
            out.write("\n")


def cmd_plot(c: Client, a: argparse.Namespace) -> None:
    from .arrays import Trajectory
    from .plot import figure

    s = Session(c, a.id)
    info = s.info()
    if info.status == "paused":
        traj = s.trajectory(max(0.0, a.until - info.sim_time) or 1e-9, every=a.every) if a.until > info.sim_time else Trajectory.of([s.state()])
    else:
        states = []
        with s.stream(rate_hz=a.rate) as live:
            for st in live:
                states.append(st)
                if st.sim_time >= a.until:
                    break
        traj = Trajectory.of(states)
    figure(traj, a.out, obstacles=s.obstacles(), title=f"session {a.id}: {info.name or info.preset or ''}, t = {traj.times[0]:.1f}–{traj.times[-1]:.1f} s")
    print(f"wrote {a.out}: {len(traj)} states, t {traj.times[0]:.2f}–{traj.times[-1]:.2f} s, final error {traj.error_max[-1]:.4f}")


def cmd_recordings(c: Client, a: argparse.Namespace) -> None:
    rows = [[r.name, r.session, f"{r.size / 1e6:.2f} MB", _f(r.duration_s, 1), r.message_count, r.state] for r in c.recordings()]
    print(_table(rows, ["name", "session", "size", "length s", "messages", "state"]))


def cmd_download(c: Client, a: argparse.Namespace) -> None:
    path = c.download(a.name, a.output, progress=not a.quiet)
    print(path)


def _values(text: str) -> List[Any]:
    """``a,b,c`` or ``start:stop:count`` (evenly spaced, both ends in)."""
    if text.count(":") == 2:
        lo, hi, n = text.split(":")
        return [float(x) for x in np.linspace(float(lo), float(hi), int(n))]
    return [_value(x) for x in text.split(",") if x]


def cmd_sweep(c: Client, a: argparse.Namespace) -> None:
    vary: Dict[str, List[Any]] = {}
    for item in a.vary or []:
        key, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"formation sweep: --vary takes key=values, got {item!r}")
        vary[key] = _values(text)
    seeds = _values(a.seeds) if ("," in a.seeds or ":" in a.seeds) else list(range(1, int(a.seeds) + 1))
    seeds = [int(s) for s in seeds]
    r = sweep(c, a.preset, vary, seeds=seeds, until=a.until, settle_below=a.settle_below, spec=overrides(a.set or []) or None,
              progress=a.csv is not None and sys.stderr.isatty())
    r.to_csv(a.csv or sys.stdout)
    if a.plot:
        r.plot(a.plot)
    print(f"{len(r.rows)} runs in {r.wall_s:.1f} s" + (f"; table {a.csv}" if a.csv else "") + (f"; plot {a.plot}" if a.plot else ""), file=sys.stderr)


# -- the parser --------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    def connection(defaults: bool) -> argparse.ArgumentParser:
        # After the command too (`formation sessions --url ...`), where it
        # must not undo one given before it: no defaults there.
        c = argparse.ArgumentParser(add_help=False)
        url = os.environ.get("FORMATION_URL", "http://127.0.0.1:8080") if defaults else argparse.SUPPRESS
        token = os.environ.get("FORMATION_TOKEN") if defaults else argparse.SUPPRESS
        c.add_argument("--url", default=url, help="the server (default $FORMATION_URL or http://127.0.0.1:8080)")
        c.add_argument("--token", default=token, help="an API token (default $FORMATION_TOKEN)")
        return c

    common = connection(False)
    p = argparse.ArgumentParser(prog="formation", description="formation-server from a terminal.", parents=[connection(True)])
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    def add(name: str, fn: Any, help: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, parents=[common], help=help, description=help)
        sp.set_defaults(fn=fn)
        return sp

    add("presets", cmd_presets, "list the scenario presets")
    add("sessions", cmd_sessions, "list the sessions")
    sp = add("create", cmd_create, "create a session from a preset (or a spec file), with overrides")
    sp.add_argument("preset", nargs="?", help="a preset's name (see `formation presets`)")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="an override: seed=3, rate_hz=20, paused=true, k_vl=0.02, params.vehicle.body_radius=0.3 (repeatable)")
    sp.add_argument("--spec", help="a JSON spec file (GET /v1/presets/NAME gives one to start from)")
    sp.add_argument("-q", "--quiet", action="store_true", help="print only the new session's id")
    sp = add("fork", cmd_fork, "a new session from a session's exact state at a past tick, with changes")
    sp.add_argument("id", type=int)
    sp.add_argument("tick", type=int, help="a tick within the session's history")
    sp.add_argument("--name", help="the fork's name (default: fork of NAME at tick TICK)")
    sp.add_argument("--gain", action="append", metavar="KEY=VALUE", help="a gain changed at the tick: k_vl=0.02 (repeatable)")
    sp.add_argument("--move", action="append", nargs=3, metavar=("OBSTACLE", "DX", "DY"), help="move an obstacle at the tick (repeatable)")
    sp.add_argument("--paused", choices=["true", "false"], help="paused or running (default: as the session is now)")
    sp.add_argument("-q", "--quiet", action="store_true", help="print only the new session's id")
    sp = add("rm", cmd_rm, "delete sessions")
    sp.add_argument("ids", nargs="+", type=int, metavar="ID")
    sp = add("watch", cmd_watch, "a live view of a session: tick, sim time, error, clearance, contacts, the leader")
    sp.add_argument("id", type=int)
    sp.add_argument("--rate", type=float, default=10, help="redraws a second (default %(default)s)")
    sp.add_argument("--frames", type=int, default=0, help="stop after this many states (default: never)")
    sp.add_argument("--plain", action="store_true", help="one line per state instead of redrawing in place")
    sp = add("teleop", cmd_teleop, "drive the leader with the arrow keys or WASD (+/- speed, space stops, q quits)")
    sp.add_argument("id", type=int)
    sp.add_argument("--speed", type=float, default=0.5, help="the starting speed, a fraction of the leader's max_speed (default %(default)s)")
    sp.add_argument("--repeat-delay", type=float, default=0.7, help="seconds a key counts as held after its first press, before the terminal repeats it (default %(default)s)")
    sp.add_argument("--release", type=float, default=0.15, help="seconds after a key's last repeat that it counts as released (default %(default)s)")
    sp = add("plot", cmd_plot, "plot a session's paths and error up to a sim time (a paused session is advanced, a running one watched)")
    sp.add_argument("id", type=int)
    sp.add_argument("--until", type=float, required=True, help="sim time to stop at, s")
    sp.add_argument("--out", default="formation.png", help="the figure (default %(default)s)")
    sp.add_argument("--every", type=int, default=1, help="a paused session: ticks between samples (default %(default)s)")
    sp.add_argument("--rate", type=float, default=25, help="a running session: states a second (default %(default)s)")
    add("recordings", cmd_recordings, "list the recordings")
    sp = add("download", cmd_download, "download a recording (resumes a partial download)")
    sp.add_argument("name")
    sp.add_argument("-o", "--output", help="file or folder (default: its name, here)")
    sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sp = add("sweep", cmd_sweep, "run a preset over a grid of parameters and seeds as one experiment on the server; a table (CSV) and a plot")
    sp.add_argument("preset")
    sp.add_argument("--vary", action="append", metavar="KEY=VALUES", help="k_vl=0.005,0.01,0.02 or k_vl=0.005:0.05:10 (repeatable: a grid)")
    sp.add_argument("--seeds", default="1", help="how many seeds (1..N), or a list 3,7,9 (default %(default)s)")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE", help="a fixed override for every run")
    sp.add_argument("--until", type=float, help="sim seconds per run (default: the preset's duration)")
    sp.add_argument("--settle-below", type=float, default=0.1, help="the error under which a run counts as settled (default %(default)s)")
    sp.add_argument("--csv", help="write the table here (default: standard output)")
    sp.add_argument("--plot", help="write the plot here (needs matplotlib)")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    a = parser().parse_args(argv)
    try:
        with Client(a.url, a.token) as c:
            a.fn(c, a)
    except FormationError as e:
        print(f"formation: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
