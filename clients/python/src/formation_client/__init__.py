"""A client for formation-server: sessions over HTTP, live streams and
commands over its WebSocket, recordings, trajectories and parameter sweeps.

    from formation_client import Client
    c = Client("http://127.0.0.1:8080")
    s = c.create("paper-fig6-diamond", seed=3, paused=True)
    traj = s.trajectory(60)          # arrays: traj.positions (T, n, 2), traj.error_max ...
    with s.stream() as live:
        s.resume()
        for state in live:
            print(state.tick, state.metrics.formation_error_max)

See docs/python.md in the repository.
"""

from .arrays import Comparison, StateArrays, Trajectory
from .client import Client, Session
from .errors import Disconnected, FormationError
from .experiment import SweepResult, settle_time, sweep, trajectory
from .experiments import Experiment
from .models import Ack, AdvanceResult, ForkOrigin, Health, History, Leader, Metrics, PresetSummary, Recording, SeekResult, SessionInfo, State, Vehicle
from .stream import AsyncStream, Stream

__all__ = [
    "Ack", "AdvanceResult", "AsyncStream", "Client", "Comparison", "Disconnected", "Experiment", "ForkOrigin", "FormationError",
    "Health", "History", "Leader", "Metrics", "PresetSummary", "Recording", "SeekResult", "Session", "SessionInfo", "State",
    "StateArrays", "Stream", "SweepResult", "Trajectory",
    "Vehicle", "settle_time", "sweep", "trajectory",
]
__version__ = "0.1.0"
