//! The links between vehicles, and from the virtual leader to the vehicles
//! that follow it: what each vehicle last received of each, and the
//! messages on their way.
//!
//! Link `k < L` is formation link `k` (its receiver the vehicle whose
//! neighbour it is, its sender the neighbour); link `L + i` is vehicle
//! `i`'s link from the leader. At each broadcast every sender's handle
//! point (the leader's position) goes out on each of its links, where it
//! is lost, delayed, or noised; a vehicle holds the newest value it
//! received until a newer one arrives (zero-order hold).

use super::draws::{self, Purpose};
use super::{CommParameters, LossModel, SensingParameters};
use crate::formation::Formation;
use crate::geometry::Vec2;
use crate::kinematics::Kinematics;

/// One message on its way.
#[derive(Debug, Clone, Copy)]
struct Message {
    link: u32,
    sent: u64,
    x: f64,
    y: f64,
}

/// What a link is doing, as the edges show it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// Its last message got through, or is on its way.
    Up,
    /// The last broadcast on it was lost.
    Lost,
    /// Out of range, or an end is silent: nothing can get through.
    Down,
}

/// Every link's hold and the messages on their way.
#[derive(Debug, Clone)]
pub(crate) struct Links {
    comm: CommParameters,
    neighbour_sigma: f64,
    key: draws::Key,
    /// Formation links: their receiver and sender.
    receiver: Vec<u32>,
    sender: Vec<u32>,
    /// Whether each vehicle has a link from the leader.
    follows: Vec<bool>,
    /// What each link's receiver holds, and the tick it was sent at.
    held_x: Vec<f64>,
    held_y: Vec<f64>,
    sent: Vec<u64>,
    state: Vec<LinkState>,
    /// Gilbert-Elliott: whether each link is in its bad state.
    bad: Vec<bool>,
    /// Slot `t % len` holds the messages that arrive at tick `t`.
    wheel: Vec<Vec<Message>>,
    /// The sim time of the next broadcast.
    next_broadcast: f64,
    /// The tick of the last exchange: the step from it used what is held.
    exchanged: u64,
    /// Its slot in the wheel.
    slot: usize,
    /// Messages sent and delivered, since the start.
    pub sent_total: u64,
    pub delivered_total: u64,
    /// The sum of the ages of the held values at each step, and the number
    /// of values summed, for the mean age.
    pub age_sum: u64,
    pub age_count: u64,
    /// The links counted in the ages (the formation's, and the leader's to
    /// the vehicles that follow it), and the sum of their `sent` ticks.
    counted: u64,
    sent_sum: u64,
    /// The leader offset each vehicle's step reads: `d + q_VL - held`, so
    /// that the step's `q_VL - h - d` is `held - h - d`.
    pub lead_dx: Vec<f64>,
    pub lead_dy: Vec<f64>,
}

impl Links {
    /// Links that start at `tick` holding the true positions of `now` and
    /// `leader` (as sent at `tick`: age 0).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        tick: u64,
        comm: Option<CommParameters>,
        sensing: Option<SensingParameters>,
        seed: u64,
        formation: &Formation,
        now: &Kinematics,
        leader: Vec2,
    ) -> Links {
        let comm = comm.unwrap_or_default();
        let n = formation.len();
        let mut receiver = Vec::new();
        for i in 0..n {
            receiver.extend(formation.links(i).map(|_| i as u32));
        }
        let sender = formation.neighbour.clone();
        let total = sender.len() + n;
        let mut held_x: Vec<f64> = sender.iter().map(|&j| now.hx[j as usize]).collect();
        let mut held_y: Vec<f64> = sender.iter().map(|&j| now.hy[j as usize]).collect();
        held_x.resize(total, leader.x);
        held_y.resize(total, leader.y);
        let follows: Vec<bool> = formation.leader_offset.iter().map(Option::is_some).collect();
        let counted = (sender.len() + follows.iter().filter(|f| **f).count()) as u64;
        Links {
            counted,
            sent_sum: counted * tick,
            neighbour_sigma: sensing.map_or(0.0, |s| s.neighbour_sigma),
            key: draws::Key::new(seed, Purpose::Message),
            receiver,
            sender,
            follows,
            held_x,
            held_y,
            sent: vec![tick; total],
            state: vec![LinkState::Up; total],
            bad: vec![false; total],
            wheel: vec![Vec::new(); comm.delay_max as usize + 1],
            next_broadcast: 0.0,
            exchanged: tick,
            slot: 0,
            sent_total: 0,
            delivered_total: 0,
            age_sum: 0,
            age_count: 0,
            lead_dx: vec![0.0; n],
            lead_dy: vec![0.0; n],
            comm,
        }
    }

    /// The formation links' count.
    fn formation_links(&self) -> usize {
        self.sender.len()
    }

    /// The held positions of the formation links, in link order.
    pub fn heard(&self) -> (&[f64], &[f64]) {
        let l = self.formation_links();
        (&self.held_x[..l], &self.held_y[..l])
    }

    /// Each link's age (how many steps old what it held was when the last
    /// step used it), state and held value: the formation links, then each
    /// vehicle's leader link.
    pub fn ages(&self) -> impl Iterator<Item = (u64, LinkState, Vec2)> + '_ {
        let tick = self.exchanged;
        let held = self.held_x.iter().zip(&self.held_y).map(|(x, y)| Vec2::new(*x, *y));
        self.sent.iter().zip(&self.state).zip(held).map(move |((s, st), h)| (tick.saturating_sub(*s), *st, h))
    }

    /// Broadcasts when one is due, then delivers what arrives at `tick`,
    /// and sets the leader offsets each vehicle's step reads.
    #[allow(clippy::too_many_arguments)]
    pub fn exchange(
        &mut self,
        tick: u64,
        time: f64,
        dt: f64,
        now: &Kinematics,
        leader: Vec2,
        formation: &Formation,
        silent: &[bool],
    ) {
        // The wheel's slot of this tick: one division a step, not one a message.
        self.slot = (tick % self.wheel.len() as u64) as usize;
        if time + 1e-9 * dt >= self.next_broadcast {
            let period = self.comm.broadcast_hz.map_or(dt, |hz| (1.0 / hz).max(dt));
            self.next_broadcast = (self.next_broadcast + period).max(time + period - 1e-9 * dt);
            self.broadcast(tick, now, leader, silent);
        }
        self.exchanged = tick;
        let slot = self.slot;
        let mut arrived = std::mem::take(&mut self.wheel[slot]);
        for m in arrived.drain(..) {
            let k = m.link as usize;
            // Delays may reorder messages: the newest sent is kept.
            if m.sent >= self.sent[k] {
                // Every link a message comes on is counted in the ages.
                self.sent_sum += m.sent - self.sent[k];
                (self.held_x[k], self.held_y[k], self.sent[k]) = (m.x, m.y, m.sent);
            }
            self.delivered_total += 1;
        }
        self.wheel[slot] = arrived;
        let l = self.formation_links();
        for (i, d) in formation.leader_offset.iter().enumerate() {
            let d = d.unwrap_or_else(Vec2::zeros);
            self.lead_dx[i] = d.x + leader.x - self.held_x[l + i];
            self.lead_dy[i] = d.y + leader.y - self.held_y[l + i];
        }
        // Σ (tick - sent) over the counted links, with Σ sent kept as it changes.
        self.age_sum += self.counted * tick - self.sent_sum;
        self.age_count += self.counted;
    }

    fn broadcast(&mut self, tick: u64, now: &Kinematics, leader: Vec2, silent: &[bool]) {
        let range2 = self.comm.range.map(|r| r * r);
        for k in 0..self.formation_links() {
            let (i, j) = (self.receiver[k] as usize, self.sender[k] as usize);
            let (hj, hi) = (Vec2::new(now.hx[j], now.hy[j]), Vec2::new(now.hx[i], now.hy[i]));
            let out_of_range = range2.is_some_and(|r2| (hj - hi).norm_squared() > r2);
            if silent[i] || silent[j] || out_of_range {
                self.state[k] = LinkState::Down;
                continue;
            }
            self.send(k, tick, hj, true);
        }
        let l = self.formation_links();
        for (i, &quiet) in silent.iter().enumerate() {
            if !self.follows[i] {
                continue;
            }
            if quiet {
                self.state[l + i] = LinkState::Down;
                continue;
            }
            self.send(l + i, tick, leader, false);
        }
    }

    /// One message on link `k`: lost, or on its way with its delay. Its
    /// draws come from one hash: the loss from its low half, the burst
    /// state from its high half, the delay and the noise each from a hash
    /// of it, drawn only when they are modelled.
    fn send(&mut self, k: usize, tick: u64, value: Vec2, noised: bool) {
        self.sent_total += 1;
        let bits = self.key.at(k as u64, tick);
        let (u_loss, u_burst) = draws::halves_of(bits);
        let p = match self.comm.loss {
            None => 0.0,
            Some(LossModel::Bernoulli { p }) => p,
            Some(LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }) => {
                self.bad[k] = if self.bad[k] { u_burst >= p_bg } else { u_burst < p_gb };
                if self.bad[k] {
                    loss_bad
                } else {
                    loss_good
                }
            }
        };
        if u_loss < p {
            self.state[k] = LinkState::Lost;
            return;
        }
        self.state[k] = LinkState::Up;
        let (lo, hi) = (self.comm.delay_min, self.comm.delay_max);
        let delay = if lo == hi { lo } else { draws::between_of(draws::next(bits, 2), lo, hi) };
        let mut v = value;
        if noised && self.neighbour_sigma > 0.0 {
            let (a, b) = draws::normal_pair_of(draws::next(bits, 3));
            v += Vec2::new(a, b) * self.neighbour_sigma;
        }
        if hi == 0 {
            // No delay: held at once, as its slot would deliver it this tick.
            self.sent_sum += tick - self.sent[k];
            (self.held_x[k], self.held_y[k], self.sent[k]) = (v.x, v.y, tick);
            self.delivered_total += 1;
            return;
        }
        let mut slot = self.slot + delay as usize;
        if slot >= self.wheel.len() {
            slot -= self.wheel.len();
        }
        self.wheel[slot].push(Message { link: k as u32, sent: tick, x: v.x, y: v.y });
    }

    /// The bytes it holds on the heap.
    pub fn heap_bytes(&self) -> usize {
        let per_link = 2 * 8 + 8 + 1 + 1;
        self.held_x.capacity() * per_link
            + (self.receiver.capacity() + self.sender.capacity()) * 4
            + self.follows.capacity()
            + (self.lead_dx.capacity() + self.lead_dy.capacity()) * 8
            + self.wheel.iter().map(|w| w.capacity() * std::mem::size_of::<Message>()).sum::<usize>()
            + self.wheel.capacity() * std::mem::size_of::<Vec<Message>>()
    }
}
