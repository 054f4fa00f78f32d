"""Typed views of what the server sends, matching ``api/openapi.json`` and
``api/ws/`` (``tests/test_contract.py`` fails when they drift apart).

Each model is a frozen dataclass built from the JSON by :func:`build`;
fields the server adds later are ignored here until the model learns them.
Obstacles, leader modes and specs stay plain dicts: they are what a client
writes as much as reads, in the API's own shapes.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from dataclasses import dataclass
from typing import Any, Dict, List, Optional


@dataclass(frozen=True)
class V2:
    x: float
    y: float


@dataclass(frozen=True)
class Metrics:
    """The formation's metrics at one tick (``MetricsWire``)."""

    formation_error_max: float
    formation_error_rms: float
    contacts: int
    vehicle_obstacle_contacts: int
    vehicle_vehicle_contacts: int
    active_contacts: int
    faulted: int
    #: Vehicles failing now (stopped, drifting, silent), and failures begun.
    failing: int
    failures: int
    min_clearance: Optional[float] = None
    min_clearance_run: Optional[float] = None
    #: While links are modelled: the share of messages not lost (they arrive
    #: after their delay), and the mean age (steps) of what the vehicles
    #: acted on; None otherwise.
    link_delivery_ratio: Optional[float] = None
    link_mean_age: Optional[float] = None


@dataclass(frozen=True)
class Timing:
    """How well a session keeps its schedule (``TimingWire``)."""

    late_ticks: int
    skipped_ticks: int
    lateness_max_ms: float
    step_time_mean_us: float


@dataclass(frozen=True)
class Links:
    ws: str
    foxglove: str


@dataclass(frozen=True)
class RecordingStatus:
    state: str
    messages: int
    states: int
    dropped_states: int
    dropped_events: int
    file: Optional[str] = None
    error: Optional[str] = None


@dataclass(frozen=True)
class ForkOrigin:
    """The session and tick a fork started from (``ForkOrigin``)."""

    parent: int
    tick: int


@dataclass(frozen=True)
class SessionInfo:
    """A session's status, settings and metrics (``SessionInfo``)."""

    id: int
    status: str
    created_at_ms: int
    rate_hz: float
    real_time_factor: float
    unthrottled: bool
    tick: int
    sim_time: float
    vehicles: int
    obstacles: int
    clients: int
    metrics: Metrics
    timing: Timing
    links: Links
    name: Optional[str] = None
    preset: Optional[str] = None
    error: Optional[str] = None
    recording: Optional[RecordingStatus] = None
    #: The node of the cluster that runs it; None on a server that runs alone.
    node: Optional[str] = None
    #: Where a fork came from; None for a session made from a spec.
    fork: Optional[ForkOrigin] = None


@dataclass(frozen=True)
class Vehicle:
    """One vehicle at one tick (``VehicleOut``)."""

    x: float
    y: float
    theta: float
    speed: float
    omega: float
    handle: V2
    error: float
    status: str
    clearance: Optional[float] = None


@dataclass(frozen=True)
class Leader:
    """The virtual leader (``LeaderOut``); ``mode`` as the API writes it."""

    position: V2
    velocity: V2
    heading: float
    mode: Dict[str, Any]
    arrived: bool
    waypoint: Optional[int] = None


@dataclass(frozen=True)
class State:
    """Every vehicle, the leader and the metrics at one tick (``StateFrame``).

    ``skipped`` counts the frames this client let go by before this one
    because it read more slowly than they came (0 from HTTP)."""

    session: int
    tick: int
    sim_time: float
    command_seq: int
    paused: bool
    vehicles: List[Vehicle]
    leader: Leader
    metrics: Metrics
    forces: Optional[List[Dict[str, Any]]] = None
    #: The obstacles at this tick, when asked for (``obstacles=True``).
    obstacles: Optional[List[Dict[str, Any]]] = None
    #: While links are modelled: each link's ``to``, ``from`` (None: the
    #: leader), ``age`` (steps) and ``state`` (``up``, ``lost``, ``down``).
    links: Optional[List[Dict[str, Any]]] = None
    skipped: int = 0

    def arrays(self) -> "StateArrays":
        """The vehicles as numpy arrays; see :class:`StateArrays`."""
        from .arrays import StateArrays

        return StateArrays.of(self)


@dataclass(frozen=True)
class Recording:
    """A recording on the server (``RecordingInfo``)."""

    name: str
    size: int
    state: str
    session: Optional[int] = None
    start_ns: Optional[int] = None
    end_ns: Optional[int] = None
    message_count: Optional[int] = None
    #: The node of the cluster whose folder holds it; None on a server alone.
    node: Optional[str] = None

    @property
    def duration_s(self) -> Optional[float]:
        if self.start_ns is None or self.end_ns is None:
            return None
        return (self.end_ns - self.start_ns) / 1e9


@dataclass(frozen=True)
class PresetSummary:
    """A preset in the list; ``duration`` is the sim time after which the
    paper's claim can be checked."""

    name: str
    description: str
    duration: float


@dataclass(frozen=True)
class AdvanceSample:
    """The metrics at one tick of an advance (``AdvanceSample``)."""

    tick: int
    sim_time: float
    metrics: Metrics


@dataclass(frozen=True)
class AdvanceResult:
    """What ``advance`` did (``AdvanceResult``); with ``sample_every``,
    the metrics on the way in ``samples``."""

    steps: int
    tick: int
    sim_time: float
    metrics: Metrics
    samples: Optional[List[AdvanceSample]] = None
    states: Optional[List[State]] = None


@dataclass(frozen=True)
class Capacity:
    """Whether the server admits newcomers now (``Capacity``): when not,
    new sessions, recordings and viewers get ``503 over_capacity``."""

    admitting: bool
    cpu_percent: float
    cpu_limit_percent: float
    tick_lateness_p99_ms: float
    tick_lateness_limit_ms: float
    recorder_busy_percent: float
    recorder_busy_limit_percent: float
    recorded_states_dropped: int
    refused_sessions: int
    refused_recordings: int
    refused_viewers: int
    reason: Optional[str] = None
    message: Optional[str] = None


@dataclass(frozen=True)
class Health:
    status: str
    sessions: int
    uptime_s: float
    version: str
    capacity: Capacity


@dataclass(frozen=True)
class Ack:
    """A command applied (``Ack``): the first tick that reflects it."""

    tick: int
    command_seq: int
    request_id: Optional[Any] = None
    result: Optional[Any] = None


@dataclass(frozen=True)
class Keyframe:
    """A kept copy of a session's world (``KeyframeWire``)."""

    tick: int
    sim_time: float


@dataclass(frozen=True)
class History:
    """How far back a session's past reaches (``HistoryWire``): any tick
    from ``first_tick`` to ``last_tick`` can be had with
    ``Session.state(tick=...)``. ``commands`` are the events the commands
    made, each with the tick that first shows it."""

    enabled: bool
    first_tick: int
    first_time: float
    last_tick: int
    last_time: float
    keyframe_every: int
    keyframes: List[Keyframe]
    bytes: int
    budget_bytes: int
    keyframes_thinned: int
    keyframes_dropped: int
    commands: List[Dict[str, Any]]


@dataclass(frozen=True)
class SeekResult:
    """What a seek did (``SeekResult``)."""

    from_tick: int
    to_tick: int
    commands_dropped: int
    command_seq: int


if typing.TYPE_CHECKING:  # pragma: no cover
    from .arrays import StateArrays

_PLANS: Dict[type, Any] = {}


def _identity(v: Any) -> Any:
    return v


def _to_float(v: Any) -> Any:
    return float(v) if isinstance(v, int) and not isinstance(v, bool) else v


def _converter(tp: Any) -> Any:
    """A function from JSON to ``tp``, worked out once per field."""
    origin = typing.get_origin(tp)
    if origin is typing.Union:
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) != 1:
            return _identity
        conv = _converter(inner[0])
        return lambda v: None if v is None else conv(v)
    if origin in (list, List):
        (item,) = typing.get_args(tp)
        conv = _converter(item)
        if conv is _identity:
            return lambda v: None if v is None else list(v)
        return lambda v: None if v is None else [conv(x) for x in v]
    if dataclasses.is_dataclass(tp):
        return lambda v: None if v is None else build(tp, v)
    if tp is float:
        return _to_float
    return _identity


def _plan(cls: type) -> Any:
    plan = _PLANS.get(cls)
    if plan is None:
        hints = typing.get_type_hints(cls, vars(sys.modules[__name__]))
        plan = _PLANS[cls] = [(f.name, _converter(hints[f.name])) for f in dataclasses.fields(cls)]
    return plan


T = typing.TypeVar("T")


def build(cls: typing.Type[T], data: Dict[str, Any]) -> T:
    """``cls`` from its JSON object; unknown keys are left out."""
    return cls(**{name: conv(data[name]) for name, conv in _plan(cls) if name in data})  # type: ignore[call-arg]


#: Which schema in api/ each model mirrors (checked by tests/test_contract.py).
SCHEMAS = {
    V2: "V2",
    Metrics: "MetricsWire",
    Timing: "TimingWire",
    Links: "SessionLinks",
    RecordingStatus: "RecordingStatus",
    SessionInfo: "SessionInfo",
    Vehicle: "VehicleOut",
    Leader: "LeaderOut",
    State: "StateFrame",
    Recording: "RecordingInfo",
    PresetSummary: "PresetSummary",
    AdvanceResult: "AdvanceResult",
    AdvanceSample: "AdvanceSample",
    Health: "Health",
    Capacity: "Capacity",
    Ack: "Ack",
    ForkOrigin: "ForkOrigin",
    Keyframe: "KeyframeWire",
    History: "HistoryWire",
    SeekResult: "SeekResult",
}
#: Fields of ours that the server does not send.
CLIENT_ONLY = {State: {"skipped"}}
