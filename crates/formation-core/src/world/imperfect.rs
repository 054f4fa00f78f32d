//! The world's side of the models beyond the paper (`crate::imperfect`):
//! its links, the failures of its vehicles, and the commands that change
//! them between steps.

use super::{VehicleStatus, World};
use crate::geometry::Vec2;
use crate::imperfect::links::{LinkState, Links};
use crate::imperfect::{ActuationParameters, CommParameters, Failure, ScheduledFailure, SensingParameters};
use crate::kinematics::sin_cos;
use crate::metrics::SimEvent;
use crate::params::{check_finite, ParameterError};
use crate::vehicle::VehicleState;

/// What the world keeps of its vehicles' failures.
#[derive(Debug, Clone, Default)]
pub(super) struct Failures {
    /// Each vehicle's, if any.
    pub now: Vec<Option<Failure>>,
    /// Whether each vehicle's radio is off, and how many are.
    pub silent: Vec<bool>,
    pub silent_count: usize,
    /// The schedule: `(sim time, vehicle, failure or recovery)`, by time,
    /// and the first entry not yet due.
    pub schedule: Vec<(f64, usize, Option<Failure>)>,
    pub due: usize,
}

/// A link as the edges show it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkView {
    /// The vehicle that receives on it.
    pub receiver: usize,
    /// The vehicle that sends on it; `None`: the virtual leader.
    pub sender: Option<usize>,
    /// How many steps old what the receiver held was when the last step
    /// used it (0 before the first step, and for a perfect link).
    pub age: u64,
    /// Up, its last message lost, or down.
    pub state: LinkState,
    /// What the receiver holds: the sender's handle point (the leader's
    /// position) as last received.
    pub heard: Vec2,
}

/// The links' totals since the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkTotals {
    /// Messages broadcast on a link that was not down.
    pub sent: u64,
    /// Messages not lost: they arrive after their delay (the last few
    /// may still be on their way).
    pub delivered: u64,
    /// The mean age of what the vehicles held, steps, over every step.
    pub mean_age: f64,
}

pub(super) fn check_schedule(list: &[ScheduledFailure], n: usize) -> Result<(), ParameterError> {
    for (k, f) in list.iter().enumerate() {
        let at = |field: &str| format!("faults[{k}].{field}");
        if f.vehicle >= n {
            return Err(ParameterError::new(at("vehicle"), format!("there are {n} vehicles, got {}", f.vehicle)));
        }
        check_finite(&at("at"), f.at)?;
        if f.at < 0.0 {
            return Err(ParameterError::new(at("at"), format!("must be 0 or more, got {}", f.at)));
        }
        if let Some(u) = f.until {
            check_finite(&at("until"), u)?;
            if u <= f.at {
                return Err(ParameterError::new(at("until"), format!("must be after at ({}), got {u}", f.at)));
            }
        }
    }
    Ok(())
}

impl Failures {
    pub fn new(n: usize, list: &[ScheduledFailure]) -> Failures {
        let mut schedule: Vec<(f64, usize, Option<Failure>)> = Vec::new();
        for f in list {
            schedule.push((f.at, f.vehicle, Some(f.failure)));
            if let Some(u) = f.until {
                schedule.push((u, f.vehicle, None));
            }
        }
        // By time, and in the spec's order at the same time.
        schedule.sort_by(|a, b| a.0.total_cmp(&b.0));
        Failures { now: vec![None; n], silent: vec![false; n], silent_count: 0, schedule, due: 0 }
    }
}

impl World {
    /// Whether the links must be modelled: some model of them is on, or a
    /// vehicle is silent.
    fn needs_links(&self) -> bool {
        self.params.comm.is_some()
            || self.params.sensing.is_some_and(|s| s.neighbour_sigma > 0.0)
            || self.failures.silent_count > 0
    }

    /// Starts the links afresh (each holding the true value now), or ends
    /// them, as the parameters and failures now ask.
    pub(super) fn renew_links(&mut self) {
        self.links = self.needs_links().then(|| {
            let p = &self.params;
            Box::new(Links::new(
                self.tick,
                p.comm,
                p.sensing,
                p.seed,
                &self.formation,
                &self.now,
                self.leader.position(),
            ))
        });
    }

    /// Changes the link model from the next step on; the links start
    /// afresh, each holding the true value now. `None`: perfect links.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the field out of range; nothing changes.
    pub fn set_comm(&mut self, comm: Option<CommParameters>) -> Result<(), ParameterError> {
        if let Some(c) = &comm {
            c.validate()?;
        }
        self.params.comm = comm;
        self.renew_links();
        Ok(())
    }

    /// Changes the sensors' noise from the next step on.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the field out of range; nothing changes.
    pub fn set_sensing(&mut self, sensing: Option<SensingParameters>) -> Result<(), ParameterError> {
        if let Some(s) = &sensing {
            s.validate()?;
        }
        let renew = self.params.sensing.map(|s| s.neighbour_sigma) != sensing.map(|s| s.neighbour_sigma);
        self.params.sensing = sensing;
        if renew {
            self.renew_links();
        }
        self.obstacles_dirty = true;
        Ok(())
    }

    /// Changes the drive from the next step on.
    ///
    /// # Errors
    ///
    /// [`ParameterError`] naming the field out of range; nothing changes.
    pub fn set_actuation(&mut self, actuation: Option<ActuationParameters>) -> Result<(), ParameterError> {
        if let Some(a) = &actuation {
            a.validate()?;
        }
        self.params.actuation = actuation;
        Ok(())
    }

    /// Makes vehicle `vehicle` fail now (`Some`), or recover (`None`).
    ///
    /// # Errors
    ///
    /// [`ParameterError`] on `vehicle` when there is no such vehicle, or
    /// it has faulted (it is held for good); nothing changes.
    pub fn set_failure(&mut self, vehicle: usize, failure: Option<Failure>) -> Result<(), ParameterError> {
        let n = self.len();
        if vehicle >= n {
            return Err(ParameterError::new("vehicle", format!("there are {n} vehicles, got {vehicle}")));
        }
        if let VehicleStatus::Faulted(reason) = self.status[vehicle] {
            return Err(ParameterError::new(
                "vehicle",
                format!("vehicle {vehicle} has faulted ({}) and is held for good", reason.name()),
            ));
        }
        self.fail(vehicle, failure);
        Ok(())
    }

    /// Each vehicle's failure now.
    pub fn failures(&self) -> &[Option<Failure>] {
        &self.failures.now
    }

    fn fail(&mut self, i: usize, failure: Option<Failure>) {
        let before = self.failures.now[i];
        if before == failure {
            return;
        }
        if before.is_some() {
            self.failing -= 1;
        }
        if before == Some(Failure::Stop) {
            self.ok[i] = 1;
        }
        if failure == Some(Failure::Stop) {
            // At rest where it is, and no longer integrated.
            let x = self.now.state(i);
            let (s, c) = sin_cos(x.theta);
            self.now.set(i, VehicleState { speed: 0.0, omega: 0.0, ..x }, c, s, self.params.vehicle.handle_distance);
            self.ok[i] = 0;
        }
        if failure.is_some() {
            self.failing += 1;
            self.metrics.failures += 1;
        }
        self.failures.now[i] = failure;
        self.status[i] = failure.map_or(VehicleStatus::Ok, VehicleStatus::Failing);
        let silent = failure == Some(Failure::Silent);
        if self.failures.silent[i] != silent {
            self.failures.silent[i] = silent;
            if silent {
                self.failures.silent_count += 1;
            } else {
                self.failures.silent_count -= 1;
            }
            if self.links.is_none() || !self.needs_links() {
                self.renew_links();
            }
        }
        self.metrics.failing = self.failing;
    }

    /// The failures and recoveries the schedule has due by now, as events
    /// of the step to `tick`.
    pub(super) fn fail_as_scheduled(&mut self, tick: u64, time: f64) {
        let eps = 1e-9 * self.params.dt;
        while let Some(&(at, vehicle, failure)) = self.failures.schedule.get(self.failures.due) {
            if at > self.time + eps {
                break;
            }
            self.failures.due += 1;
            // A vehicle that faulted stays held.
            if matches!(self.status[vehicle], VehicleStatus::Faulted(_)) {
                continue;
            }
            self.fail(vehicle, failure);
            self.events.push(SimEvent::VehicleFailure { tick, time, vehicle, failure });
        }
    }

    /// Every link, when links are modelled: each vehicle's from its
    /// neighbours in formation order, then each leader link. A link with
    /// a silent end is down from the moment it goes silent, before the
    /// next broadcast finds it so.
    pub fn links(&self) -> Option<impl Iterator<Item = LinkView> + '_> {
        let links = self.links.as_ref()?;
        let f = &self.formation;
        let n = self.len();
        let formation = (0..n).flat_map(move |i| f.links(i).map(move |k| (i, Some(f.neighbour[k] as usize))));
        let leader = (0..n).filter(move |&i| f.leader_offset[i].is_some()).map(|i| (i, None));
        let ages: Vec<(u64, LinkState, Vec2)> = links.ages().collect();
        let l = f.neighbour.len();
        Some(formation.enumerate().map(|(k, (i, j))| (k, i, j)).chain(leader.map(move |(i, j)| (l + i, i, j))).map(
            move |(k, receiver, sender)| {
                let (age, state, heard) = ages[k];
                let quiet = |i: usize| self.failures.silent[i];
                let state = if quiet(receiver) || sender.is_some_and(quiet) { LinkState::Down } else { state };
                LinkView { receiver, sender, age, state, heard }
            },
        ))
    }

    /// The links' totals, when links are modelled.
    pub fn link_totals(&self) -> Option<LinkTotals> {
        let l = self.links.as_ref()?;
        Some(LinkTotals {
            sent: l.sent_total,
            delivered: l.delivered_total,
            mean_age: if l.age_count == 0 { 0.0 } else { l.age_sum as f64 / l.age_count as f64 },
        })
    }
}
