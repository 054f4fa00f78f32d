"""Binary state frames (``encoding="binary"`` on a stream): one binary
WebSocket message per state, laid out in ``api/ws/state-frame-binary.md``,
read here into the JSON frame's shape so that a :class:`~formation_client.State`
is the same whichever way it came. The leader's mode comes in a frame as
a code only; its parameters are kept from the description and the
``leader_mode`` events (:class:`LeaderModes`)."""

from __future__ import annotations

import math
import struct
from typing import Any, Dict, List, Optional, Tuple

MAGIC = b"FST1"
MODES = ("hold", "go_to", "path", "velocity", "twist")
STATUSES = ("ok", "non_finite", "runaway", "stopped", "drifting", "silent")
LINK_STATES = ("up", "lost", "down")
LEADER = 0xFFFFFFFF
NO_WAYPOINT = 0xFFFFFFFF

_HEADER = struct.Struct("<4sIIIII QQdQ 5d II 4d 5Q")
_VEHICLE = struct.Struct("<9dII")
_FORCES = struct.Struct("<14dII")
# Added at the end of a forces record: the other vehicles' push.
_FORCES_VEHICLES = struct.Struct("<2d")
# Added at the end of the header: failures, the links' metrics, the links.
_HEADER_MORE = struct.Struct("<QQddII")
_LINK = struct.Struct("<IIII")


class LeaderModes:
    """The leader's modes by the tick each took effect at (a frame of an
    earlier tick can arrive after a command's event), the last few kept."""

    def __init__(self) -> None:
        self._modes: List[Tuple[float, Dict[str, Any]]] = []

    def described(self, mode: Dict[str, Any]) -> None:
        self._modes = [(-math.inf, mode)]

    def changed(self, tick: int, mode: Dict[str, Any]) -> None:
        self._modes.append((tick, mode))
        del self._modes[:-8]

    def at(self, tick: int, kind: str) -> Dict[str, Any]:
        kept = next((m for t, m in reversed(self._modes) if t <= tick), None)
        return kept if kept is not None and kept.get("mode") == kind else {"mode": kind}


def _num(v: float) -> Optional[float]:
    return None if math.isnan(v) else v


def decode_state(buf: bytes, modes: LeaderModes) -> Dict[str, Any]:
    """A binary state frame as the JSON ``state`` message would have it."""
    if len(buf) < _HEADER.size or buf[:4] != MAGIC:
        raise ValueError("not a binary state frame (magic FST1)")
    (_, header, n, vbytes, fbytes, flags, session, tick, sim_time, command_seq, lx, ly, lvx, lvy, heading, code, waypoint,
     emax, erms, cmin, cmin_run, contacts, vo, vv, active, faulted) = _HEADER.unpack_from(buf, 0)
    if len(buf) < header + n * (vbytes + fbytes) or vbytes < _VEHICLE.size or (fbytes and fbytes < _FORCES.size):
        raise ValueError("a binary state frame shorter than its records")
    vehicles = []
    for i in range(n):
        x, y, theta, speed, omega, hx, hy, error, clearance, status, _ = _VEHICLE.unpack_from(buf, header + i * vbytes)
        vehicles.append({"x": x, "y": y, "theta": theta, "speed": speed, "omega": omega, "handle": {"x": hx, "y": hy},
                         "error": error, "clearance": _num(clearance), "status": STATUSES[status] if status < len(STATUSES) else "ok"})
    kind = MODES[code] if code < len(MODES) else "hold"
    m: Dict[str, Any] = {
        "type": "state", "session": session, "tick": tick, "sim_time": sim_time, "command_seq": command_seq,
        "paused": bool(flags & 1), "vehicles": vehicles,
        "leader": {"position": {"x": lx, "y": ly}, "velocity": {"x": lvx, "y": lvy}, "heading": heading,
                   "mode": modes.at(tick, kind), "waypoint": None if waypoint == NO_WAYPOINT else waypoint, "arrived": bool(flags & 2)},
        "metrics": {"formation_error_max": emax, "formation_error_rms": erms, "min_clearance": _num(cmin),
                    "min_clearance_run": _num(cmin_run), "contacts": contacts, "vehicle_obstacle_contacts": vo,
                    "vehicle_vehicle_contacts": vv, "active_contacts": active, "faulted": faulted},
    }
    links, lbytes = 0, 0
    if header >= _HEADER.size + _HEADER_MORE.size:
        failing, failures, ratio, age, links, lbytes = _HEADER_MORE.unpack_from(buf, _HEADER.size)
        m["metrics"].update({"failing": failing, "failures": failures, "link_delivery_ratio": _num(ratio),
                             "link_mean_age": _num(age)})
    if links:
        at = header + n * (vbytes + fbytes)
        if lbytes < _LINK.size or len(buf) < at + links * lbytes:
            raise ValueError("a binary state frame shorter than its links")
        m["links"] = []
        for k in range(links):
            to, frm, age, state = _LINK.unpack_from(buf, at + k * lbytes)
            m["links"].append({"to": to, "from": None if frm == LEADER else frm, "age": age,
                               "state": LINK_STATES[min(state, 2)]})
    if fbytes:
        at = header + n * vbytes
        forces = []
        for i in range(n):
            f = _FORCES.unpack_from(buf, at + i * fbytes)
            v2 = lambda k: {"x": f[k], "y": f[k + 1]}  # noqa: E731
            one = {"leader": v2(0), "neighbours": v2(2), "obstacles": v2(4), "obstacles_rotated": v2(6),
                   "damping": v2(8), "control": v2(10), "force": f[12], "torque": f[13], "obstacles_sensed": f[14]}
            # Records are read by the sizes the header gives, so a server
            # that writes more than we know, or less, still parses.
            if fbytes >= _FORCES.size + _FORCES_VEHICLES.size:
                vx, vy = _FORCES_VEHICLES.unpack_from(buf, at + i * fbytes + _FORCES.size)
                one["vehicles"] = {"x": vx, "y": vy}
            forces.append(one)
        m["forces"] = forces
    return m
