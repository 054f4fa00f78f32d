"""The WebSocket side: a session's live states and events, and commands
answered by their acks. :class:`Stream` for plain code (a reader thread
keeps the socket drained), :class:`AsyncStream` for asyncio.

A slow reader is never behind: a state not yet taken is replaced by the
newer one, and the next state taken says how many it replaced
(``State.skipped``). A dropped connection is opened again by itself (with
a growing pause, up to 5 s) with the same subscription, and says so (the
``on_status`` callback, the ``status`` attribute, and a log line on the
``formation_client`` logger); commands waiting for an ack then fail with
:class:`~formation_client.errors.Disconnected`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import json
import logging
import threading
import time
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any, AsyncIterator, Callable, Deque, Dict, Iterable, Iterator, Optional

from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.asyncio.client import connect as connect_async
from websockets.sync.client import connect as connect_sync

from .binary import LeaderModes, decode_state
from .errors import Disconnected, FormationError
from .models import Ack, State, build

if TYPE_CHECKING:  # pragma: no cover
    from .client import Session

log = logging.getLogger("formation_client")

#: Close codes after which opening again cannot help.
FINAL_CLOSES = {1000: "the session ended", 1011: "the session failed", 4404: "no such session"}
MAX_MESSAGE = 64 << 20
EVENTS_KEPT = 4096


ENCODINGS = ("json", "binary")


def _query(rate_hz: float, forces: bool, encoding: str = "json") -> str:
    q = f"?frame_rate_hz={float(rate_hz):g}&forces={'true' if forces else 'false'}"
    return q + ("&encoding=binary" if encoding == "binary" else "")


def _refusal(e: Exception) -> Optional[FormationError]:
    """The server's refusal of the upgrade (404 no session, 401, 403...), if it was one."""
    if isinstance(e, InvalidStatus):
        r = e.response
        try:
            body = json.loads(r.body.decode()) if r.body else None
        except ValueError:
            body = None
        return FormationError.from_body(r.status_code, body)
    return None


class _Commands:
    """What both streams share: commands as messages, by request id."""

    def _command(self, message: Dict[str, Any]) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def set_leader(self, mode: Dict[str, Any]) -> Any:
        return self._command({"type": "set_leader", "leader": mode})

    def hold(self) -> Any:
        return self.set_leader({"mode": "hold"})

    def go_to(self, x: float, y: float, speed: Optional[float] = None) -> Any:
        mode: Dict[str, Any] = {"mode": "go_to", "target": {"x": float(x), "y": float(y)}}
        if speed is not None:
            mode["speed"] = float(speed)
        return self.set_leader(mode)

    def follow_path(self, waypoints: Iterable[Any], speed: float, looping: bool = False) -> Any:
        pts = [{"x": float(x), "y": float(y)} for x, y in waypoints]
        return self.set_leader({"mode": "path", "waypoints": pts, "speed": float(speed), "looping": bool(looping)})

    def velocity(self, vx: float, vy: float) -> Any:
        return self.set_leader({"mode": "velocity", "velocity": {"x": float(vx), "y": float(vy)}})

    def add_obstacle(self, obstacle: Dict[str, Any]) -> Any:
        return self._command({"type": "add_obstacle", "obstacle": obstacle})

    def move_obstacle(self, obstacle_id: int, dx: float, dy: float) -> Any:
        return self._command({"type": "move_obstacle", "id": int(obstacle_id), "by": {"x": float(dx), "y": float(dy)}})

    def replace_obstacle(self, obstacle_id: int, obstacle: Dict[str, Any]) -> Any:
        return self._command({"type": "replace_obstacle", "id": int(obstacle_id), "obstacle": obstacle})

    def remove_obstacle(self, obstacle_id: int) -> Any:
        return self._command({"type": "remove_obstacle", "id": int(obstacle_id)})

    def pause(self) -> Any:
        return self._command({"type": "pause"})

    def resume(self) -> Any:
        return self._command({"type": "resume"})

    def update(self, **patch: Any) -> Any:
        """The body of ``PATCH /v1/sessions/{id}``: gains, rate, real-time factor..."""
        return self._command({"type": "update", "patch": patch})


class _Base(_Commands):
    """What both streams share: their state, the messages they take in,
    and what to do when a connection ends."""

    def __init__(self, session: "Session", rate_hz: float, forces: bool, reconnect: bool,
                 on_status: Optional[Callable[[str, str], None]], timeout: float, give_up_after: float, encoding: str = "json"):
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding: must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
        self.session = session
        self.encoding = encoding
        self._modes = LeaderModes()
        self.rate_hz, self.forces = float(rate_hz), bool(forces)
        self.reconnect, self.on_status, self.timeout, self.give_up_after = reconnect, on_status, timeout, give_up_after
        self.status = "connecting"
        self.reconnects = 0
        self.description: Optional[Dict[str, Any]] = None
        self.events: Deque[Dict[str, Any]] = collections.deque(maxlen=EVENTS_KEPT)
        self._latest: Optional[Dict[str, Any]] = None
        self._replaced = 0
        self._ended: Optional[BaseException] = None
        self._finished = False
        self._pending: Dict[int, Any] = {}
        self._ids = itertools.count(1)
        self._ws: Any = None
        self._closing = False

    def _url(self) -> str:
        return self.session.client.ws_url(f"v1/sessions/{self.session.id}/ws") + _query(self.rate_hz, self.forces, self.encoding)

    def _lock(self) -> Any:
        return contextlib.nullcontext()

    def _state_arrived(self) -> None:  # pragma: no cover - each stream wakes its reader its way
        raise NotImplementedError

    def _described_now(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def _say(self, status: str, detail: str = "") -> None:
        self.status = status
        quiet = status in ("live", "connecting") or detail in ("closed by the client", "the session ended")
        (log.info if quiet else log.warning)("session %s stream %s%s", self.session.id, status, f": {detail}" if detail else "")
        if self.on_status:
            try:
                self.on_status(status, detail)
            except Exception:  # a callback's bug is not the stream's
                log.exception("on_status raised")

    def _receive(self, raw: Any) -> None:
        m = decode_state(raw, self._modes) if isinstance(raw, (bytes, bytearray, memoryview)) else json.loads(raw)
        kind = m.get("type")
        if kind == "state":
            with self._lock():
                if self._latest is not None:
                    self._replaced += 1
                self._latest = m
                self._state_arrived()
        elif kind == "event":
            self.events.append(m)
            if m.get("event", {}).get("kind") == "leader_mode":
                self._modes.changed(m["tick"], m["event"]["mode"])
        elif kind == "description":
            self.description = m
            self._modes.described(m["leader"]["mode"])
            self._described_now()
        elif kind in ("ack", "error"):
            with self._lock():
                f = self._pending.pop(m.get("request_id"), None)
            if f is not None and not f.done():
                if kind == "ack":
                    f.set_result(build(Ack, m))
                else:
                    f.set_exception(FormationError(0, m.get("code", "error"), m.get("message", ""), m.get("field")))

    def _take(self) -> State:
        """The newest state (there is one), with how many it replaced."""
        with self._lock():
            m, skipped = self._latest, self._replaced
            self._latest, self._replaced = None, 0
        state = build(State, m)  # type: ignore[arg-type]
        object.__setattr__(state, "skipped", skipped)
        return state

    def _fail_pending(self, why: str) -> None:
        with self._lock():
            pending, self._pending = self._pending, {}
        for f in pending.values():
            if not f.done():
                f.set_exception(Disconnected(why))

    def _end(self, error: Optional[BaseException], why: str) -> None:
        self._fail_pending(why)
        with self._lock():
            self._ended, self._finished = error, True
            self._state_arrived()
        self._described_now()
        self._say("closed", why)

    def _after(self, ws: Any, error: Optional[BaseException], lost_at: Optional[float]) -> Optional[float]:
        """After a connection ended (``ws`` closed, or ``error`` raised): ends
        the stream and returns None, or returns since when it is lost and
        says it is reconnecting."""
        if self._closing:
            self._end(None, "closed by the client")
            return None
        if error is None:
            code = ws.close_code if ws.close_code is not None else 1006
            reason = ws.close_reason or FINAL_CLOSES.get(code, "the connection dropped")
            if code in FINAL_CLOSES:
                self._end(None if code == 1000 else FormationError(0, "closed", f"{FINAL_CLOSES[code]}: {reason}"), reason)
                return None
            why = f"closed {code} {reason}"
        else:
            refusal = _refusal(error)
            # Refused for good: a token that may not; or, on the first
            # connection only, no such session (after a restart the server
            # may not have it again yet, so a reconnection keeps trying).
            first = self.description is None
            if refusal is not None and (refusal.status in (401, 403) or (first and refusal.status in (404, 409))):
                self._end(refusal, str(refusal))
                return None
            why = str(error) or type(error).__name__
        self._fail_pending(why)
        if not self.reconnect:
            self._end(Disconnected(why), why)
            return None
        lost_at = lost_at or time.monotonic()
        if time.monotonic() - lost_at > self.give_up_after:
            self._end(Disconnected(f"gave up after {self.give_up_after:g} s: {why}"), why)
            return None
        self.reconnects += 1
        self._say("reconnecting", why)
        return lost_at


class Stream(_Base):
    """Session ``session``'s live stream at ``rate_hz`` states a second.

    Iterate it for states (it ends when the session does); send commands
    with its methods, each of which waits for the ack and returns the tick
    it applied at (:meth:`send` returns the whole :class:`Ack`).
    ``encoding="binary"`` asks for binary state frames (a third of the
    bytes, no JSON to parse; see :mod:`formation_client.binary`): the
    states are the same."""

    def __init__(self, session: "Session", rate_hz: float = 25.0, forces: bool = False, reconnect: bool = True,
                 on_status: Optional[Callable[[str, str], None]] = None, timeout: float = 10.0, give_up_after: float = 60.0,
                 encoding: str = "json"):
        super().__init__(session, rate_hz, forces, reconnect, on_status, timeout, give_up_after, encoding)
        self._cond = threading.Condition()
        self._described = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"formation-stream-{session.id}", daemon=True)
        self._thread.start()
        # Opened (or refused) before the constructor returns.
        self._described.wait(timeout)
        if self._ended is not None and self.description is None:
            raise self._ended

    def _lock(self) -> Any:
        return self._cond

    def _state_arrived(self) -> None:
        self._cond.notify_all()

    def _described_now(self) -> None:
        self._described.set()

    def _run(self) -> None:
        pause, lost_at = 0.25, None
        while True:
            ws, error = None, None
            try:
                with connect_sync(self._url(), open_timeout=self.timeout, max_size=MAX_MESSAGE) as ws:
                    self._ws = ws
                    pause, lost_at = 0.25, None
                    self._say("live")
                    try:
                        for raw in ws:
                            self._receive(raw)
                    except ConnectionClosed:
                        pass
            except (OSError, WebSocketException, TimeoutError) as e:
                error = e
            finally:
                self._ws = None
            lost_at = self._after(ws, error, lost_at)
            if lost_at is None:
                return
            time.sleep(pause)
            pause = min(pause * 2, 5.0)

    # -- the caller's side ------------------------------------------------

    def next(self, timeout: Optional[float] = None) -> Optional[State]:
        """The newest state not yet taken, waiting up to ``timeout`` seconds
        (None: for ever) for one; None when the stream has ended."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None:
                if self._finished:
                    if self._ended is not None:
                        raise self._ended
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"no state within {timeout} s")
                self._cond.wait(left)
        return self._take()

    def __iter__(self) -> Iterator[State]:
        while True:
            s = self.next()
            if s is None:
                return
            yield s

    def send(self, command: Dict[str, Any], timeout: Optional[float] = None) -> Ack:
        """Sends a command (a message of ``api/ws/client/``) and waits for
        its ack; raises the server's error, or Disconnected."""
        ws = self._ws
        if ws is None:
            raise Disconnected("not connected" if not self._finished else "the stream has ended")
        rid = next(self._ids)
        f: Future = Future()
        with self._cond:
            self._pending[rid] = f
        try:
            ws.send(json.dumps({**command, "request_id": rid}))
        except (ConnectionClosed, OSError) as e:
            with self._cond:
                self._pending.pop(rid, None)
            raise Disconnected(str(e)) from e
        return f.result(self.timeout if timeout is None else timeout)

    def _command(self, message: Dict[str, Any]) -> int:
        return self.send(message).tick

    def subscribe(self, rate_hz: Optional[float] = None, forces: Optional[bool] = None) -> int:
        """Changes this client's frame rate or forces (kept across reconnects)."""
        msg: Dict[str, Any] = {"type": "subscribe"}
        if rate_hz is not None:
            msg["frame_rate_hz"] = float(rate_hz)
        if forces is not None:
            msg["forces"] = bool(forces)
        tick = self._command(msg)
        if rate_hz is not None:
            self.rate_hz = float(rate_hz)
        if forces is not None:
            self.forces = bool(forces)
        return tick

    def close(self) -> None:
        self._closing = True
        ws = self._ws
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass
        self._thread.join(5)

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def describe(session: "Session") -> Dict[str, Any]:
    """The session's description (spec, gains, leader limits, obstacles, places)."""
    with connect_sync(session.client.ws_url(f"v1/sessions/{session.id}/ws") + _query(1, False), max_size=MAX_MESSAGE) as ws:
        for raw in ws:
            m = json.loads(raw)
            if m.get("type") == "description":
                return m
    raise Disconnected("closed before the description")


class AsyncStream(_Base):
    """:class:`Stream` for asyncio: ``async with session.astream() as s:``,
    then ``async for state in s`` and ``await s.go_to(x, y)``."""

    def __init__(self, session: "Session", rate_hz: float = 25.0, forces: bool = False, reconnect: bool = True,
                 on_status: Optional[Callable[[str, str], None]] = None, timeout: float = 10.0, give_up_after: float = 60.0,
                 encoding: str = "json"):
        super().__init__(session, rate_hz, forces, reconnect, on_status, timeout, give_up_after, encoding)
        self._changed: Optional[asyncio.Event] = None
        self._described: Optional[asyncio.Event] = None
        self._task: Optional["asyncio.Task[None]"] = None

    async def __aenter__(self) -> "AsyncStream":
        await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def open(self) -> None:
        self._changed, self._described = asyncio.Event(), asyncio.Event()
        self._task = asyncio.create_task(self._run())
        try:
            await asyncio.wait_for(self._described.wait(), self.timeout)
        except asyncio.TimeoutError:
            pass
        if self._ended is not None and self.description is None:
            raise self._ended

    def _state_arrived(self) -> None:
        assert self._changed is not None
        self._changed.set()

    def _described_now(self) -> None:
        assert self._described is not None
        self._described.set()

    async def _run(self) -> None:
        pause, lost_at = 0.25, None
        while True:
            ws, error = None, None
            try:
                async with connect_async(self._url(), open_timeout=self.timeout, max_size=MAX_MESSAGE) as ws:
                    self._ws = ws
                    pause, lost_at = 0.25, None
                    self._say("live")
                    try:
                        async for raw in ws:
                            self._receive(raw)
                    except ConnectionClosed:
                        pass
            except (OSError, WebSocketException, asyncio.TimeoutError) as e:
                error = e
            finally:
                self._ws = None
            lost_at = self._after(ws, error, lost_at)
            if lost_at is None:
                return
            await asyncio.sleep(pause)
            pause = min(pause * 2, 5.0)

    async def next(self) -> Optional[State]:
        """The newest state not yet taken (waiting for one); None once ended."""
        assert self._changed is not None, "open the stream first (async with)"
        while self._latest is None:
            if self._finished:
                if self._ended is not None:
                    raise self._ended
                return None
            self._changed.clear()
            await self._changed.wait()
        return self._take()

    def __aiter__(self) -> AsyncIterator[State]:
        return self._states()

    async def _states(self) -> AsyncIterator[State]:
        while True:
            s = await self.next()
            if s is None:
                return
            yield s

    async def send(self, command: Dict[str, Any], timeout: Optional[float] = None) -> Ack:
        ws = self._ws
        if ws is None:
            raise Disconnected("not connected" if not self._finished else "the stream has ended")
        rid = next(self._ids)
        f: "asyncio.Future[Ack]" = asyncio.get_running_loop().create_future()
        self._pending[rid] = f
        try:
            await ws.send(json.dumps({**command, "request_id": rid}))
        except (ConnectionClosed, OSError) as e:
            self._pending.pop(rid, None)
            raise Disconnected(str(e)) from e
        return await asyncio.wait_for(f, self.timeout if timeout is None else timeout)

    async def _command(self, message: Dict[str, Any]) -> int:  # type: ignore[override]
        return (await self.send(message)).tick

    async def close(self) -> None:
        self._closing = True
        ws = self._ws
        if ws is not None:
            await ws.close()
        if self._task is not None:
            try:
                await asyncio.wait_for(self._task, 5)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                self._task.cancel()
