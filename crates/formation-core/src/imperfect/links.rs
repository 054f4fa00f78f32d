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

use std::hint::select_unpredictable;

use super::draws::{self, Purpose};
use super::{CommParameters, LossModel, SensingParameters};
use crate::formation::Formation;
use crate::geometry::Vec2;
use crate::kinematics::Kinematics;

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

/// What a link's receiver holds: the value, and the tick it was sent at.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Held {
    pub x: f64,
    pub y: f64,
    pub sent: u64,
}

/// What this broadcast puts on a link, and whether it goes.
#[derive(Debug, Clone, Copy, Default)]
struct Out {
    x: f64,
    y: f64,
    go: Go,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[repr(u8)]
enum Go {
    /// It is sent.
    #[default]
    Sent,
    /// The link is down: nothing is sent.
    Down,
    /// There is no such link (a vehicle that does not follow the leader).
    None,
}

/// A message on its way: its value and the tick it was sent at, plus one
/// (0: the entry was never written). An entry is not emptied when its
/// message arrives: met again a whole number of rows later, it is no
/// newer than what its link holds, so it changes nothing.
#[derive(Debug, Clone, Copy, Default)]
struct Flying {
    x: f64,
    y: f64,
    sent_plus_one: u64,
}

/// Every loss model as Gilbert-Elliott's four probabilities, each as the
/// 24-bit draw it takes to reach it: a uniform `u = d / 2²⁴` is below `p`
/// exactly when the whole number `d` is below `⌈p 2²⁴⌉`, so the draws are
/// compared as integers, with the same outcomes. Bernoulli is never bad
/// and loses `p` while good; no model loses nothing.
#[derive(Debug, Clone, Copy)]
struct Loss {
    p_gb: u32,
    p_bg: u32,
    good: u32,
    bad: u32,
}

impl Loss {
    fn of(model: Option<LossModel>) -> Loss {
        let (p_gb, p_bg, good, bad) = match model {
            None => (0.0, 0.0, 0.0, 0.0),
            Some(LossModel::Bernoulli { p }) => (0.0, 0.0, p, p),
            Some(LossModel::GilbertElliott { p_gb, p_bg, loss_good, loss_bad }) => (p_gb, p_bg, loss_good, loss_bad),
        };
        // Exact: a probability times a power of two, rounded up.
        let t = |p: f64| (p * (1u32 << 24) as f64).ceil() as u32;
        Loss { p_gb: t(p_gb), p_bg: t(p_bg), good: t(good), bad: t(bad) }
    }
}

/// Every link's hold and the messages on their way.
///
/// Each link sends at most one message a step, and a message arrives
/// within `delay_max + 1` steps, so the messages on their way fit in
/// `delay_max + 1` rows of one entry a link: row `t % rows` holds what
/// arrives at tick `t`. Of two messages that arrive on a link at the same
/// tick the receiver keeps the newer, so the newer takes the entry. A
/// broadcast is three passes over the links in order (what goes, its
/// noise, where it goes), none with a branch on a draw: the draws of
/// neighbouring links are in flight together, and a lost message is
/// stored too, where nothing reads it.
#[derive(Debug, Clone)]
pub(crate) struct Links {
    comm: CommParameters,
    loss: Loss,
    neighbour_sigma: f64,
    /// The keys of each message's loss, burst and delay, and of its noise.
    loss_key: draws::Key,
    noise_key: draws::Key,
    /// Formation links: their receiver and sender.
    receiver: Vec<u32>,
    sender: Vec<u32>,
    /// Whether each vehicle has a link from the leader.
    follows: Vec<bool>,
    /// This broadcast's messages.
    out: Vec<Out>,
    /// What each link's receiver holds, and one more entry that takes what
    /// a lost message would have set.
    held: Vec<Held>,
    state: Vec<LinkState>,
    /// Gilbert-Elliott: whether each link is in its bad state.
    bad: Vec<bool>,
    /// The messages on their way, row by row, and one more entry for lost
    /// messages (none at all without a delay).
    flying: Vec<Flying>,
    rows: usize,
    /// The sim time of the next broadcast.
    next_broadcast: f64,
    /// The tick of the last exchange: the step from it used what is held.
    exchanged: u64,
    /// Its row.
    row: usize,
    /// Messages sent, and of those the ones not lost (delivered, or on
    /// their way), since the start.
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
        let mut held: Vec<Held> =
            sender.iter().map(|&j| Held { x: now.hx[j as usize], y: now.hy[j as usize], sent: tick }).collect();
        held.resize(total + 1, Held { x: leader.x, y: leader.y, sent: tick });
        let follows: Vec<bool> = formation.leader_offset.iter().map(Option::is_some).collect();
        let counted = (sender.len() + follows.iter().filter(|f| **f).count()) as u64;
        let rows = comm.delay_max as usize + 1;
        let flying = if comm.delay_max == 0 { 0 } else { rows * total + 1 };
        Links {
            counted,
            sent_sum: counted * tick,
            loss: Loss::of(comm.loss),
            neighbour_sigma: sensing.map_or(0.0, |s| s.neighbour_sigma),
            loss_key: draws::Key::new(seed, Purpose::Message),
            noise_key: draws::Key::new(seed, Purpose::Noise),
            receiver,
            sender,
            follows,
            out: vec![Out::default(); total],
            held,
            state: vec![LinkState::Up; total],
            bad: vec![false; total],
            flying: vec![Flying::default(); flying],
            rows,
            next_broadcast: 0.0,
            exchanged: tick,
            row: 0,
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

    /// What the formation links hold, in link order.
    pub fn heard(&self) -> &[Held] {
        &self.held[..self.formation_links()]
    }

    /// Each link's age (how many steps old what it held was when the last
    /// step used it), state and held value: the formation links, then each
    /// vehicle's leader link.
    pub fn ages(&self) -> impl Iterator<Item = (u64, LinkState, Vec2)> + '_ {
        let tick = self.exchanged;
        self.held.iter().zip(&self.state).map(move |(h, st)| (tick.saturating_sub(h.sent), *st, Vec2::new(h.x, h.y)))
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
        // The row of this tick: one division a step, not one a message.
        self.row = (tick % self.rows as u64) as usize;
        if time + 1e-9 * dt >= self.next_broadcast {
            let period = self.comm.broadcast_hz.map_or(dt, |hz| (1.0 / hz).max(dt));
            self.next_broadcast = (self.next_broadcast + period).max(time + period - 1e-9 * dt);
            self.address(now, leader, silent);
            if self.neighbour_sigma > 0.0 {
                let l = self.formation_links();
                noise(self.noise_key, tick, self.neighbour_sigma, &mut self.out[..l]);
            }
            self.send(tick);
        }
        self.exchanged = tick;
        if !self.flying.is_empty() {
            self.deliver();
        }
        let l = self.formation_links();
        for (i, d) in formation.leader_offset.iter().enumerate() {
            let d = d.unwrap_or_else(Vec2::zeros);
            self.lead_dx[i] = d.x + leader.x - self.held[l + i].x;
            self.lead_dy[i] = d.y + leader.y - self.held[l + i].y;
        }
        // Σ (tick - sent) over the counted links, with Σ sent kept as it changes.
        self.age_sum += self.counted * tick - self.sent_sum;
        self.age_count += self.counted;
    }

    /// What each link would carry now, and whether it goes: a sender's
    /// handle point unless the link is out of range or an end is silent;
    /// the leader's position to each vehicle that follows it and is not
    /// silent.
    fn address(&mut self, now: &Kinematics, leader: Vec2, silent: &[bool]) {
        let range2 = self.comm.range.map_or(f64::INFINITY, |r| r * r);
        let l = self.formation_links();
        let (formation, lead) = self.out.split_at_mut(l);
        for ((o, &i), &j) in formation.iter_mut().zip(&self.receiver).zip(&self.sender) {
            let (i, j) = (i as usize, j as usize);
            let (hj, hi) = (Vec2::new(now.hx[j], now.hy[j]), Vec2::new(now.hx[i], now.hy[i]));
            let down = silent[i] | silent[j] | ((hj - hi).norm_squared() > range2);
            *o = Out { x: hj.x, y: hj.y, go: if down { Go::Down } else { Go::Sent } };
        }
        for ((o, &quiet), &follows) in lead.iter_mut().zip(silent).zip(&self.follows) {
            let go = if !follows {
                Go::None
            } else if quiet {
                Go::Down
            } else {
                Go::Sent
            };
            *o = Out { x: leader.x, y: leader.y, go };
        }
    }

    /// Each message of this broadcast lost, or on its way with its delay:
    /// its loss from the low 24 bits of one hash, its burst state from the
    /// next 24 and its delay from the top 16.
    fn send(&mut self, tick: u64) {
        let total = self.out.len();
        let Loss { p_gb, p_bg, good, bad: bad_loss } = self.loss;
        let (lo, hi) = (self.comm.delay_min, self.comm.delay_max);
        let delayed = !self.flying.is_empty();
        let (mut sent, mut delivered, mut newer) = (0u64, 0u64, 0u64);
        let links = self.out.iter().zip(self.state.iter_mut()).zip(self.bad.iter_mut()).enumerate();
        for (k, ((o, state), bad)) in links {
            if o.go != Go::Sent {
                if o.go == Go::Down {
                    *state = LinkState::Down;
                }
                continue;
            }
            sent += 1;
            let bits = self.loss_key.at(k as u64, tick);
            let (u_loss, u_burst) = ((bits & 0xFF_FFFF) as u32, ((bits >> 24) & 0xFF_FFFF) as u32);
            *bad = select_unpredictable(*bad, u_burst >= p_bg, u_burst < p_gb);
            let arrives = u_loss >= select_unpredictable(*bad, bad_loss, good);
            *state = select_unpredictable(arrives, LinkState::Up, LinkState::Lost);
            if !delayed {
                // No delay: held at once, as its row would deliver it this tick.
                newer += (tick - self.held[k].sent) * u64::from(arrives);
                delivered += u64::from(arrives);
                self.held[select_unpredictable(arrives, k, total)] = Held { x: o.x, y: o.y, sent: tick };
                continue;
            }
            let delay = draws::top16_between(bits, lo, hi);
            let mut row = self.row + delay as usize;
            if row >= self.rows {
                row -= self.rows;
            }
            // An entry may hold an older message arriving at the same tick:
            // the newer replaces it. One not lost counts as delivered now.
            delivered += u64::from(arrives);
            let e = select_unpredictable(arrives, row * total + k, self.rows * total);
            self.flying[e] = Flying { x: o.x, y: o.y, sent_plus_one: tick + 1 };
        }
        self.sent_total += sent;
        self.delivered_total += delivered;
        self.sent_sum += newer;
    }

    /// What arrives at `tick`: this tick's row, each entry kept by its
    /// link when it is no older than what the link holds (delays may
    /// reorder messages).
    fn deliver(&mut self) {
        let total = self.out.len();
        let row = &self.flying[self.row * total..(self.row + 1) * total];
        let mut newer = 0u64;
        for (f, h) in row.iter().zip(&mut self.held[..total]) {
            // All ones when the entry is kept: a select by masks, as a
            // branch on it would be mispredicted half the time.
            let keep = u64::from(f.sent_plus_one > h.sent).wrapping_neg();
            let sent = f.sent_plus_one.wrapping_sub(1);
            // Every link a message comes on is counted in the ages.
            newer += sent.wrapping_sub(h.sent) & keep;
            *h = Held { x: pick(keep, f.x, h.x), y: pick(keep, f.y, h.y), sent: (sent & keep) | (h.sent & !keep) };
        }
        self.sent_sum += newer;
    }

    /// The bytes it holds on the heap.
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.out.capacity() * size_of::<Out>()
            + self.held.capacity() * size_of::<Held>()
            + self.state.capacity()
            + self.bad.capacity()
            + (self.receiver.capacity() + self.sender.capacity()) * 4
            + self.follows.capacity()
            + (self.lead_dx.capacity() + self.lead_dy.capacity()) * 8
            + self.flying.capacity() * size_of::<Flying>()
    }
}

/// Each formation message's noise, from the two halves of one hash.
fn noise(key: draws::Key, tick: u64, sigma: f64, out: &mut [Out]) {
    for (k, o) in out.iter_mut().enumerate() {
        let (a, b) = draws::normal_pair_of(key.at(k as u64, tick));
        o.x += a * sigma;
        o.y += b * sigma;
    }
}

/// `a` where `mask` is all ones, `b` where it is zero.
#[inline(always)]
fn pick(mask: u64, a: f64, b: f64) -> f64 {
    f64::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formation::FormationSpec;
    use crate::vehicle::VehicleState;

    /// The links against the plainest model of them: every message that
    /// is not lost kept in a list with its arrival tick, and each link
    /// holding the newest sent of those arrived. Lost or not, delayed by
    /// how much, and with which value come from the links' own draws
    /// (their state says which were lost), so what is checked is the
    /// bookkeeping: rows, entries shared by two messages, reordering, and
    /// the count of messages not lost.
    #[test]
    fn links_hold_the_newest_message_arrived_as_a_list_of_every_message_would() {
        let formation = Formation::new(FormationSpec::circle(5, 3.0, 1, 0.0)).unwrap();
        let n = formation.len();
        let mut now = Kinematics::zeros(n);
        let comm = CommParameters {
            loss: Some(LossModel::GilbertElliott { p_gb: 0.2, p_bg: 0.3, loss_good: 0.1, loss_bad: 0.8 }),
            delay_min: 1,
            delay_max: 4,
            ..CommParameters::default()
        };
        let mut links = Links::new(0, Some(comm), None, 9, &formation, &now, Vec2::zeros());
        let total = links.state.len();
        // (arrives at, link, sent at, value)
        let mut list: Vec<(u64, usize, u64, Vec2)> = Vec::new();
        let mut want: Vec<(u64, Vec2)> = links.held[..total].iter().map(|h| (h.sent, Vec2::new(h.x, h.y))).collect();
        let silent = vec![false; n];
        let (mut sent, mut not_lost, mut delivered, mut stale, mut shared) = (0, 0, 0, 0, 0);
        for tick in 0..400u64 {
            for i in 0..n {
                let x = tick as f64 + i as f64 / 10.0;
                now.set(i, VehicleState { x, y: -x, theta: 0.0, speed: 0.0, omega: 0.0 }, 1.0, 0.0, 0.0);
            }
            let leader = Vec2::new(tick as f64, 1.0);
            links.exchange(tick, tick as f64, 1.0, &now, leader, &formation, &silent);
            for (k, state) in links.state.iter().enumerate() {
                sent += 1;
                if *state == LinkState::Up {
                    not_lost += 1;
                    let bits = links.loss_key.at(k as u64, tick);
                    let delay = draws::top16_between(bits, 1, 4);
                    let value = links.out[k];
                    list.push((tick + u64::from(delay), k, tick, Vec2::new(value.x, value.y)));
                }
            }
            let arriving: Vec<_> = list.iter().filter(|m| m.0 == tick).copied().collect();
            for &(_, k, from, value) in &arriving {
                delivered += 1;
                shared += usize::from(arriving.iter().filter(|m| m.1 == k).count() > 1);
                if from >= want[k].0 {
                    want[k] = (from, value);
                } else {
                    stale += 1;
                }
            }
            list.retain(|m| m.0 > tick);
            let got: Vec<(u64, Vec2)> = links.held[..total].iter().map(|h| (h.sent, Vec2::new(h.x, h.y))).collect();
            assert_eq!(got, want, "at tick {tick}");
            assert_eq!((links.sent_total, links.delivered_total), (sent, not_lost), "at tick {tick}");
        }
        let lost = links.sent_total - links.delivered_total;
        assert!(lost > 100 && delivered > 1000, "{lost} lost and {delivered} delivered: the test saw too little");
        assert!(stale > 50, "only {stale} messages arrived after a newer one: too few reorderings");
        assert!(shared > 50, "only {shared} messages shared an entry with another");
    }
}
