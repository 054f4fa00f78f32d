//! A session's past from its actor: the way to a past state (stepped by
//! whoever asked, off the session's task), its history as the API shows
//! it, and a seek, which puts a past state in the place of the present.

use tokio::time::Instant;

use super::actor::Actor;
use super::background;
use super::history::Past;
use super::{Moment, SessionError, Source};
use crate::wire::{EventWire, HistoryWire, SeekResult};

fn no_history() -> SessionError {
    SessionError::invalid("tick", "this session keeps no history (the server runs with --history-mib 0)")
}

impl Actor {
    /// The way to the state of `tick`; cheap (a copy of a keyframe).
    pub(super) fn past(&self, tick: u64) -> Result<Past, SessionError> {
        self.history.as_ref().ok_or_else(no_history)?.past(tick, self.world.tick())
    }

    pub(super) fn history_wire(&self) -> HistoryWire {
        match &self.history {
            Some(h) => h.wire(&self.world),
            None => HistoryWire {
                enabled: false,
                first_tick: self.world.tick(),
                first_time: self.world.time(),
                last_tick: self.world.tick(),
                last_time: self.world.time(),
                keyframe_every: 0,
                keyframes: Vec::new(),
                bytes: 0,
                budget_bytes: 0,
                keyframes_thinned: 0,
                keyframes_dropped: 0,
                commands: Vec::new(),
            },
        }
    }

    /// Goes back to `tick` and on from there: the world as it was then
    /// (its rate too), the pacing as it is now; the commands after it are
    /// dropped, and the jump is an event and a state like any other.
    pub(super) async fn seek(mut self, tick: u64, source: Source) -> (Self, Result<SeekResult, SessionError>) {
        let past = match self.past(tick) {
            Ok(p) => p,
            Err(e) => return (self, Err(e)),
        };
        // Up to a few thousand steps: on a bulk thread, as an advance.
        let reached = match background::run(move || past.run()).await {
            Ok(r) => r,
            Err(e) => return (self, Err(e)),
        };
        let from = self.world.tick();
        let dropped = self.history.as_mut().map_or(0, |h| h.truncate(tick));
        let counted = self.world.obstacles().changes();
        self.world = reached.world;
        self.world.renumber_obstacle_changes(counted);
        self.pacing.rate_hz = reached.pacing.rate_hz;
        self.deadline = Instant::now() + self.pacing.period();
        self.shared.set_clock(self.world.tick(), self.world.time());
        self.shared.set_obstacles(self.world.obstacles().len());
        let a = self.applied();
        let pacing = Some(self.pacing);
        let obstacles = crate::wire::obstacle_list(self.world.obstacles());
        let event = EventWire::Seeked { from_tick: from, to_tick: tick, commands_dropped: dropped, obstacles };
        self.emit_with(source, event, pacing);
        self.offer(Moment::Change);
        (self, Ok(SeekResult { from_tick: from, to_tick: tick, commands_dropped: dropped, command_seq: a.command_seq }))
    }
}
