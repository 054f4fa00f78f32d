//! Advancing a paused session by a number of steps or to a sim time, in
//! slices on a bulk-stepping thread, with samples of its metrics (and
//! states) on the way.

use super::actor::{Actor, SLICE};
use super::background;
use super::{Advance, AdvanceOrder, Moment, SessionError, Source};
use crate::wire::{AdvanceResult, AdvanceSample, EventWire, MetricsWire, StateFrame};

/// The most metrics samples one advance answers with (about 5 MB of JSON).
const MAX_SAMPLES: u64 = 20_000;
/// The most vehicle states one advance answers with (about 25 MB of JSON).
const MAX_SAMPLED_STATES: u64 = 100_000;

impl Actor {
    pub(super) async fn advance(
        self,
        order: AdvanceOrder,
        source: Source,
    ) -> (Self, Result<AdvanceResult, SessionError>) {
        let steps = match self.steps(order.advance) {
            Ok(steps) => steps,
            Err(e) => return (self, Err(e)),
        };
        if let Some(every) = order.sample_every {
            let max = self.limits.max_advance_steps;
            if every > max {
                return (
                    self,
                    Err(SessionError::limit("sample_every", format!("must be between 1 and {max}, got {every}"))),
                );
            }
            let samples = steps / every + 1;
            if samples > MAX_SAMPLES {
                let e = SessionError::limit(
                    "sample_every",
                    format!("{steps} steps every {every} are {samples} samples; at most {MAX_SAMPLES}"),
                );
                return (self, Err(e));
            }
            let states = samples * self.world.vehicles().len().max(1) as u64;
            if order.sample_states && states > MAX_SAMPLED_STATES {
                let e = SessionError::limit(
                    "sample_every",
                    format!("{samples} samples of {} vehicles are {states} vehicle states; at most {MAX_SAMPLED_STATES} a request (advance in chunks)", self.world.vehicles().len()),
                );
                return (self, Err(e));
            }
        }
        self.advance_by(steps, order, source).await
    }

    /// How many steps an advance asks for, within the limit.
    fn steps(&self, advance: Advance) -> Result<u64, SessionError> {
        if !self.pacing.paused {
            return Err(SessionError::NotPaused);
        }
        let max = self.limits.max_advance_steps;
        let steps = match advance {
            Advance::Steps(n) => {
                if n == 0 || n > max {
                    return Err(SessionError::limit("steps", format!("must be between 1 and {max}, got {n}")));
                }
                n
            }
            Advance::Until(t) => {
                let now = self.world.time();
                if !t.is_finite() || t <= now {
                    return Err(SessionError::invalid(
                        "until",
                        format!("must be after the current sim time {now}, got {t}"),
                    ));
                }
                let n = ((t - now) / self.world.params().dt - 1e-9).ceil();
                if n > max as f64 {
                    return Err(SessionError::limit(
                        "until",
                        format!("{t} is {n} steps away; at most {max} per request"),
                    ));
                }
                n.max(1.0) as u64
            }
        };
        Ok(steps)
    }

    /// Steps `steps` times in slices on a bulk-stepping thread, offering
    /// each slice's last state, unless the session is stopped.
    async fn advance_by(
        mut self,
        steps: u64,
        order: AdvanceOrder,
        source: Source,
    ) -> (Self, Result<AdvanceResult, SessionError>) {
        let mut done = 0;
        let every = order.sample_every;
        let mut samples = every.map(|every| Vec::with_capacity((steps / every + 1) as usize));
        let mut states = (every.is_some() && order.sample_states).then(Vec::new);
        while done < steps {
            (self, done, samples, states) = background::run(move || {
                let start = std::time::Instant::now();
                while done < steps && start.elapsed() < SLICE {
                    self.step_once();
                    done += 1;
                    if let (Some(every), Some(samples)) = (every, samples.as_mut()) {
                        if done % every == 0 || done == steps {
                            samples.push(AdvanceSample {
                                tick: self.world.tick(),
                                sim_time: self.world.time(),
                                metrics: MetricsWire::from(self.world.metrics()),
                            });
                            if let Some(states) = states.as_mut() {
                                states.push(StateFrame::capture(
                                    self.shared.id,
                                    &self.world,
                                    self.command_seq,
                                    true,
                                    false,
                                ));
                            }
                        }
                    }
                }
                self.offer(Moment::Slice);
                (self, done, samples, states)
            })
            .await;
            if self.shared.stopping() {
                break;
            }
        }
        self.command_seq += 1;
        self.emit(source, EventWire::Advanced { steps: done });
        self.offer(Moment::Change);
        let out = AdvanceResult {
            steps: done,
            tick: self.world.tick(),
            sim_time: self.world.time(),
            metrics: MetricsWire::from(self.world.metrics()),
            samples,
            states,
        };
        (self, Ok(out))
    }
}
