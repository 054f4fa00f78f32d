"""The HTTP side: :class:`Client` for the server, :class:`Session` for one
session. Every call raises :class:`~formation_client.errors.FormationError`
with the server's ``code``, ``field`` and ``message`` when refused."""

from __future__ import annotations

import math
import os
import random
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union
from urllib.parse import quote

import httpx

from .errors import FormationError
from .models import AdvanceResult, Health, History, Leader, Metrics, PresetSummary, Recording, SeekResult, SessionInfo, State, build

if TYPE_CHECKING:  # pragma: no cover
    from .experiments import Experiment

DEFAULT_URL = "http://127.0.0.1:8080"
Point = Union[Tuple[float, float], Sequence[float]]


def _v2(p: Point, name: str = "point") -> Dict[str, float]:
    """``{"x", "y"}`` from a pair; JSON has no NaN or infinity, so those
    are refused here, as the server would, naming the field."""
    x, y = (float(c) for c in p)
    for axis, v in (("x", x), ("y", y)):
        if not math.isfinite(v):
            raise FormationError(0, "invalid_field", f"must be a finite number, got {v}", f"{name}.{axis}")
    return {"x": x, "y": y}


class Client:
    """A formation-server at ``url`` (default ``$FORMATION_URL`` or
    ``http://127.0.0.1:8080``), with an API token (default
    ``$FORMATION_TOKEN``) when it needs one."""

    def __init__(self, url: Optional[str] = None, token: Optional[str] = None, timeout: float = 60.0, retry_for: float = 30.0):
        self.url = (url or os.environ.get("FORMATION_URL") or DEFAULT_URL).rstrip("/") + "/"
        self.token = token if token is not None else os.environ.get("FORMATION_TOKEN") or None
        #: How long a request refused with 429 (too many at once) is tried again.
        self.retry_for = retry_for
        headers = {"authorization": f"Bearer {self.token}"} if self.token else {}
        # Sweeps run hundreds of requests side by side from threads.
        limits = httpx.Limits(max_connections=256, max_keepalive_connections=256)
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout, limits=limits)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    # -- plumbing ---------------------------------------------------------

    def request(self, method: str, path: str, body: Any = None, **kw: Any) -> Any:
        """Sends one request; the parsed JSON answer (None when empty).
        Refused for being too many (429), it waits as the server says and
        tries again, for up to ``retry_for`` seconds."""
        give_up = time.monotonic() + self.retry_for
        while True:
            try:
                try:
                    r = self.http.request(method, path.lstrip("/"), json=body, **kw)
                except httpx.RemoteProtocolError:
                    # A kept-alive connection the server had closed (it
                    # closes one after answering a refusal without reading
                    # its body, or after an idle while): nothing was
                    # answered, so once more on a new one.
                    r = self.http.request(method, path.lstrip("/"), json=body, **kw)
            except httpx.HTTPError as e:
                raise FormationError(0, "unreachable", f"{method} {self.url}{path.lstrip('/')}: {e}") from e
            if r.status_code != 429 or time.monotonic() >= give_up:
                break
            try:
                wait = float(r.headers.get("retry-after", "1"))
            except ValueError:
                wait = 1.0
            time.sleep(min(max(wait, 0.05), max(0.0, give_up - time.monotonic())) * (0.5 + random.random()))
        if r.status_code >= 400:
            try:
                parsed = r.json()
            except ValueError:
                parsed = r.text
            raise FormationError.from_body(r.status_code, parsed)
        if not r.content:
            return None
        return r.json()

    def ws_url(self, path: str) -> str:
        """A WebSocket URL on this server (``ws:`` or ``wss:``), with the token."""
        u = self.url.replace("https://", "wss://", 1).replace("http://", "ws://", 1) + path.lstrip("/")
        if self.token:
            u += ("&" if "?" in u else "?") + "access_token=" + quote(self.token, safe="")
        return u

    # -- the server -------------------------------------------------------

    def health(self) -> Health:
        return build(Health, self.request("GET", "healthz"))

    def auth(self) -> Dict[str, Any]:
        """``{"role": ..., "tokens_required": ...}``: what this token may do."""
        return self.request("GET", "v1/auth")

    def presets(self) -> List[PresetSummary]:
        return [build(PresetSummary, p) for p in self.request("GET", "v1/presets")]

    def preset(self, name: str) -> Dict[str, Any]:
        """A preset's full spec (a dict ready to change and pass to :meth:`create`)."""
        return self.request("GET", f"v1/presets/{quote(name, safe='')}")["spec"]

    # -- sessions ---------------------------------------------------------

    def sessions(self) -> List[SessionInfo]:
        return [build(SessionInfo, s) for s in self.request("GET", "v1/sessions")]

    def session(self, id: int) -> "Session":
        """Session ``id`` (checked to exist)."""
        s = Session(self, int(id))
        s.info()
        return s

    def create(self, preset: Optional[str] = None, spec: Optional[Dict[str, Any]] = None, **overrides: Any) -> "Session":
        """A new session from a preset with overrides (``seed``, ``rate_hz``,
        ``real_time_factor``, ``paused``, ``record``, ``name``, ``params``,
        ``leader``, ...) or from a full ``spec`` (``overrides`` applied on top)."""
        body: Dict[str, Any] = dict(spec or {})
        if preset is not None:
            body["preset"] = preset
        body.update({k: v for k, v in overrides.items() if v is not None})
        info = build(SessionInfo, self.request("POST", "v1/sessions", body))
        s = Session(self, info.id)
        s.last_info = info
        return s

    def delete(self, id: int) -> None:
        self.request("DELETE", f"v1/sessions/{int(id)}")

    # -- recordings -------------------------------------------------------

    def experiment(self, preset: Optional[str] = None, spec: Optional[Dict[str, Any]] = None,
                   vary: Optional[Mapping[str, Any]] = None, seeds: Union[int, Sequence[int]] = 1, until: Optional[float] = None,
                   settle_below: Optional[float] = None, settle_for: Optional[float] = None, stop_when_settled: bool = False,
                   name: Optional[str] = None, progress: bool = False, timeout: Optional[float] = None) -> "Experiment":
        """Runs ``preset`` (with ``spec``'s overrides) or the full ``spec``
        for every combination of the ``vary`` values (by their path in the
        complete spec, ``params.gains.k_vl``; a list, or ``{"from", "to",
        "count"}``) and every seed (a count, or a list), each ``until`` sim
        seconds (default the preset's duration), stepped in batch on the
        server; waits for it (``progress`` draws a bar) and returns the
        table (:class:`Experiment`: ``.rows``, ``.table()``, ``.plot()``,
        ``.session(k)``). See docs/experiments.md."""
        from .experiments import run_experiment

        base: Dict[str, Any] = dict(spec or {})
        if preset is not None:
            base["preset"] = preset
        return run_experiment(self, base, vary, seeds=seeds, until=until, settle_below=settle_below, settle_for=settle_for,
                              stop_when_settled=stop_when_settled, name=name, progress=progress, timeout=timeout)

    def experiments(self) -> List[Dict[str, Any]]:
        """Every experiment the server keeps, as ``GET /v1/experiments/{id}`` shows it."""
        return list(self.request("GET", "v1/experiments"))

    def recordings(self) -> List[Recording]:
        return [build(Recording, r) for r in self.request("GET", "v1/recordings")]

    def delete_recording(self, name: str) -> None:
        self.request("DELETE", f"v1/recordings/{quote(name, safe='')}")

    def download(self, name: str, path: Union[str, Path, None] = None, progress: bool = True, resume: bool = True) -> Path:
        """Saves recording ``name`` to ``path`` (default: its name, here).
        With ``resume``, a partly downloaded file is continued with a
        ``Range`` request; ``progress`` draws a bar on standard error."""
        out = Path(path) if path is not None else Path(name)
        if out.is_dir():
            out = out / name
        part = out.with_name(out.name + ".download")
        have = part.stat().st_size if resume and part.exists() else 0
        headers = {"range": f"bytes={have}-"} if have else {}
        url = f"v1/recordings/{quote(name, safe='')}"
        with self.http.stream("GET", url, headers=headers) as r:
            if r.status_code == 416:  # nothing left to fetch
                r.read()
                part.replace(out)
                return out
            if r.status_code >= 400:
                r.read()
                try:
                    body: Any = r.json()
                except ValueError:
                    body = r.text
                raise FormationError.from_body(r.status_code, body)
            if r.status_code != 206:
                have = 0  # the whole file again
            total = have + int(r.headers.get("content-length", 0) or 0)
            bar = _Progress(name, total) if progress else None
            with open(part, "ab" if have else "wb") as f:
                done = have
                for chunk in r.iter_bytes(1 << 16):
                    f.write(chunk)
                    done += len(chunk)
                    if bar:
                        bar.update(done)
            if bar:
                bar.finish(done)
        part.replace(out)
        return out


class _Progress:
    """A one-line progress bar on standard error."""

    def __init__(self, name: str, total: int):
        self.name, self.total, self.shown = name, total, -1

    def update(self, done: int) -> None:
        pct = int(100 * done / self.total) if self.total else 100
        if pct != self.shown:
            self.shown = pct
            filled = pct * 30 // 100
            sys.stderr.write(f"\r{self.name}  [{'#' * filled}{'.' * (30 - filled)}] {pct:3d}%  {done / 1e6:.2f} MB")
            sys.stderr.flush()

    def finish(self, done: int) -> None:
        self.update(done)
        sys.stderr.write("\n")


class Session:
    """One session on the server. Reads go to the API each time; commands
    take effect at the session's next tick and return it."""

    def __init__(self, client: Client, id: int):
        self.client = client
        self.id = id
        self.last_info: Optional[SessionInfo] = None

    def __repr__(self) -> str:
        return f"Session({self.id}, {self.client.url!r})"

    def _path(self, rest: str = "") -> str:
        return f"v1/sessions/{self.id}{rest}"

    # -- reading ----------------------------------------------------------

    def info(self) -> SessionInfo:
        self.last_info = build(SessionInfo, self.client.request("GET", self._path()))
        return self.last_info

    def metrics(self) -> Metrics:
        return self.info().metrics

    def state(self, tick: Optional[int] = None, forces: bool = False, obstacles: bool = False) -> State:
        """The state now, or of a past ``tick`` within the session's
        history: bit for bit the state the session had then; with the
        force breakdown and the obstacles of then when asked."""
        params: Dict[str, Any] = {}
        if tick is not None:
            params["tick"] = int(tick)
        if forces:
            params["forces"] = "true"
        if obstacles:
            params["obstacles"] = "true"
        return build(State, self.client.request("GET", self._path("/state"), params=params or None))

    # -- the past ---------------------------------------------------------

    def history(self) -> History:
        """How far back the session's past reaches, its keyframes and the
        commands it took since."""
        return build(History, self.client.request("GET", self._path("/history")))

    def seek(self, tick: int) -> SeekResult:
        """Takes the session back to ``tick`` to go on from there; the
        commands after it are dropped."""
        return build(SeekResult, self.client.request("POST", self._path("/seek"), {"tick": int(tick)}))

    def fork(self, tick: int, **changes: Any) -> "Session":
        """A new session from the exact state at ``tick``, with ``changes``
        applied at that tick: ``name``, ``paused``, ``rate_hz``,
        ``real_time_factor``, ``gains={...}``, ``leader_limits={...}``,
        ``leader={...}`` (a leader mode) and ``obstacles={"add": [...],
        "replace": [...], "move": [{"id", "by"}], "remove": [ids]}``.
        Without changes it goes on bit for bit as this one did."""
        info = build(SessionInfo, self.client.request("POST", self._path("/fork"), {"tick": int(tick), **changes}))
        s = Session(self.client, info.id)
        s.last_info = info
        return s

    def compare(self, other: "Session", every: int = 1, ticks: Optional[Iterable[int]] = None):  # -> Comparison
        """This session's and ``other``'s states at the same ticks (a fork
        and its parent, say): every ``every`` ticks over the span both
        histories hold, or at ``ticks``. See :class:`Comparison`."""
        from .arrays import Comparison

        if ticks is None:
            a, b = self.history(), other.history()
            first, last = max(a.first_tick, b.first_tick), min(a.last_tick, b.last_tick)
            if first > last:
                raise ValueError(f"the two histories share no tick ({a.first_tick}-{a.last_tick} and {b.first_tick}-{b.last_tick})")
            ticks = range(first, last + 1, max(1, int(every)))
        ticks = list(ticks)
        return Comparison(ticks, [self.state(tick=t) for t in ticks], [other.state(tick=t) for t in ticks])

    def arrays(self):  # -> StateArrays
        """The state's vehicles as numpy arrays (positions, headings,
        velocities, errors, ...; see :class:`StateArrays`) in one call."""
        return self.state().arrays()

    # -- settings ---------------------------------------------------------

    def update(self, **patch: Any) -> SessionInfo:
        """Changes ``rate_hz``, ``real_time_factor``, ``gains``,
        ``leader_limits``, ``name``, ``paused``, or the models ``comm``,
        ``sensing``, ``actuation`` (None turns one off), all at once or none."""
        self.last_info = build(SessionInfo, self.client.request("PATCH", self._path(), patch))
        return self.last_info

    def set_models(self, **models: Any) -> SessionInfo:
        """Sets the models beyond the paper (docs/model.md), each a whole
        model or None for off: ``comm`` (links), ``sensing``,
        ``actuation``. ``s.set_models(comm={"loss": {"model": "bernoulli",
        "p": 0.3}, "delay_steps": 5})``."""
        unknown = set(models) - {"comm", "sensing", "actuation"}
        if unknown:
            raise TypeError(f"no model named {', '.join(sorted(unknown))}; the models are comm, sensing, actuation")
        return self.update(**models)

    def fail(self, vehicle: int, failure: Optional[str]) -> int:
        """Makes ``vehicle`` fail from the next tick on (``"stop"``,
        ``"drift"``, ``"silent"``), or recover (None); returns that tick."""
        body = {"failure": failure}
        return self.client.request("POST", self._path(f"/vehicles/{vehicle}/failure"), body)["tick"]

    def set_gains(self, **gains: Any) -> SessionInfo:
        """Changes gains (``k_vl``, ``k_iv``, ``k_ob``, ``k_f``, ``clip``,
        ``sensing_range``, ``rotation``, and the extension's
        ``vehicle_repulsion``, ``k_vv``, ``vehicle_range``,
        ``vehicle_rotation``); the others keep their values."""
        return self.update(gains=gains)

    def gains(self) -> Dict[str, Any]:
        """The current gains (from the session's description)."""
        from .stream import describe

        return describe(self)["gains"]

    def pause(self) -> SessionInfo:
        return self.update(paused=True)

    def resume(self) -> SessionInfo:
        return self.update(paused=False)

    def advance(self, steps: Optional[int] = None, until: Optional[float] = None, sample_every: Optional[int] = None,
                sample_states: bool = False) -> AdvanceResult:
        """Steps a paused session by ``steps`` ticks, or up to sim time
        ``until``; answers when done. With ``sample_every``, the result's
        ``samples`` hold the metrics every that many steps on the way, and
        with ``sample_states`` its ``states`` the whole state at each."""
        if (steps is None) == (until is None):
            raise ValueError("advance takes exactly one of steps= or until=")
        body: Dict[str, Any] = {"steps": int(steps)} if steps is not None else {"until": float(until)}  # type: ignore[arg-type]
        if sample_every is not None:
            body["sample_every"] = int(sample_every)
        if sample_states:
            body["sample_states"] = True
        return build(AdvanceResult, self.client.request("POST", self._path("/advance"), body))

    def delete(self) -> None:
        self.client.request("DELETE", self._path())

    # -- the leader -------------------------------------------------------

    def leader(self) -> Leader:
        return build(Leader, self.client.request("GET", self._path("/leader")))

    def set_leader(self, mode: Dict[str, Any]) -> int:
        """Any leader mode, as the API writes it; the tick it applies at."""
        return self.client.request("PUT", self._path("/leader"), mode)["tick"]

    def hold(self) -> int:
        return self.set_leader({"mode": "hold"})

    def go_to(self, x: float, y: float, speed: Optional[float] = None) -> int:
        mode: Dict[str, Any] = {"mode": "go_to", "target": _v2((x, y), "target")}
        if speed is not None:
            mode["speed"] = float(speed)
        return self.set_leader(mode)

    def follow_path(self, waypoints: Iterable[Point], speed: float, looping: bool = False) -> int:
        return self.set_leader({"mode": "path", "waypoints": [_v2(p, f"waypoints[{i}]") for i, p in enumerate(waypoints)], "speed": float(speed), "looping": bool(looping)})

    def velocity(self, vx: float, vy: float) -> int:
        """Teleoperation: the leader moves at (vx, vy) until the dead-man
        (``leader_limits.teleop_timeout`` of sim time) passes without another."""
        return self.set_leader({"mode": "velocity", "velocity": _v2((vx, vy), "velocity")})

    # -- obstacles --------------------------------------------------------

    def obstacles(self) -> List[Dict[str, Any]]:
        return self.client.request("GET", self._path("/obstacles"))

    def add_obstacle(self, obstacle: Dict[str, Any]) -> Dict[str, Any]:
        """Adds an obstacle (``{"type": "circle", "center": {...}, "radius": r}``,
        ``rectangle``, ``polygon``, ``polyline``); the obstacle with its id."""
        return self.client.request("POST", self._path("/obstacles"), obstacle)["obstacle"]

    def add_circle(self, x: float, y: float, radius: float) -> Dict[str, Any]:
        return self.add_obstacle({"type": "circle", "center": _v2((x, y), "center"), "radius": float(radius)})

    def add_rectangle(self, x: float, y: float, half_x: float, half_y: float, angle: float = 0.0) -> Dict[str, Any]:
        return self.add_obstacle({"type": "rectangle", "center": _v2((x, y), "center"), "half_extents": _v2((half_x, half_y), "half_extents"), "angle": float(angle)})

    def add_polygon(self, vertices: Iterable[Point]) -> Dict[str, Any]:
        return self.add_obstacle({"type": "polygon", "vertices": [_v2(p, f"vertices[{i}]") for i, p in enumerate(vertices)]})

    def move_obstacle(self, obstacle_id: int, dx: float, dy: float) -> Dict[str, Any]:
        return self.client.request("POST", self._path(f"/obstacles/{int(obstacle_id)}/move"), {"by": _v2((dx, dy), "by")})["obstacle"]

    def replace_obstacle(self, obstacle_id: int, obstacle: Dict[str, Any]) -> Dict[str, Any]:
        return self.client.request("PUT", self._path(f"/obstacles/{int(obstacle_id)}"), obstacle)["obstacle"]

    def remove_obstacle(self, obstacle_id: int) -> None:
        self.client.request("DELETE", self._path(f"/obstacles/{int(obstacle_id)}"))

    # -- streams and runs -------------------------------------------------

    def stream(self, rate_hz: float = 25.0, forces: bool = False, reconnect: bool = True, **kw: Any):
        """Live states: ``for state in session.stream(): ...``; also takes
        commands (see :class:`~formation_client.stream.Stream`, which takes
        ``on_status``, ``timeout`` and ``give_up_after`` too)."""
        from .stream import Stream

        return Stream(self, rate_hz=rate_hz, forces=forces, reconnect=reconnect, **kw)

    def astream(self, rate_hz: float = 25.0, forces: bool = False, reconnect: bool = True, **kw: Any):
        """The same for asyncio: ``async with session.astream() as s: async for state in s``."""
        from .stream import AsyncStream

        return AsyncStream(self, rate_hz=rate_hz, forces=forces, reconnect=reconnect, **kw)

    def trajectory(self, duration: float, every: int = 1):
        """Runs this (paused) session ``duration`` more sim seconds and returns
        the trajectory (:class:`~formation_client.arrays.Trajectory`), one
        sample every ``every`` ticks, the first being the state now."""
        from .experiment import trajectory

        return trajectory(self, duration, every=every)
