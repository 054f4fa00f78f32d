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
use crate::kinematics::{on_widest, Kernel, Kinematics};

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

/// A link's state as kept, one byte a link: [`LinkState`] by number.
const UP: u8 = 0;
const LOST: u8 = 1;
const DOWN: u8 = 2;

/// Whether a link sends at a broadcast, one byte a link.
const SENDS: u8 = 0;
/// The link is down: nothing is sent.
const IS_DOWN: u8 = 1;
/// There is no such link (a vehicle that does not follow the leader).
const NO_LINK: u8 = 2;

/// The lanes' pass over the messages ([`Decide`]) goes over a multiple of
/// this many links, so that its vector loop (16 links an iteration with
/// AVX-512) takes them all: LLVM compiles the scalar rest with branches
/// on the draws, which a small world's links spent most of their time in.
const PAD: usize = 16;

/// A formation message that arrived and was kept: its link and delay.
#[derive(Debug, Clone, Copy, Default)]
struct Kept {
    link: u32,
    delay: u32,
}

/// Every link's hold and the messages on their way.
///
/// A message carries its sender's handle point (the leader's position)
/// at the tick it is sent, plus its noise, a pure function of its link
/// and that tick: what is on its way is known from its delay alone. So
/// the positions of the last `rows = delay_max + 1` broadcasts are kept,
/// row `t % rows` for tick `t`, and, since each link sends at most one
/// message a step and it arrives within `rows` steps, the messages on
/// their way are `rows` rows of one byte a link: row `t % rows` holds the
/// delays (plus one; 0: none) of what arrives at tick `t`, and is emptied
/// as it is delivered. Of two messages that arrive on a link at the same
/// tick the receiver keeps the newer, so the newer takes the entry.
///
/// A broadcast is three passes over the links in order (what goes; its
/// loss, burst state and delay, in lanes; where it goes), delivery two
/// (which arrival each link keeps; the kept ones' values and noise, so
/// that only those are drawn), and none has a branch on a draw: a lost
/// message is stored too, in an entry nothing reads.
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
    /// Each vehicle's link from the leader as it goes when the vehicle is
    /// not silent: [`SENDS`], or [`NO_LINK`] for one that does not follow.
    lead_go: Vec<u8>,
    /// Whether each link sends at this broadcast ([`SENDS`] and others).
    /// This and the arrays of [`Decide`] are padded to a multiple of
    /// [`PAD`] with links that do not exist.
    go: Vec<u8>,
    /// What each link's receiver holds.
    held: Vec<Held>,
    /// Each link's state ([`UP`] and others).
    state: Vec<u8>,
    /// Gilbert-Elliott: whether each link is in its bad state (all ones
    /// when it is), and the same after this broadcast.
    bad: Vec<u64>,
    bad_next: Vec<u64>,
    /// This broadcast's messages: the entry of `arriving` each takes, and
    /// its delay.
    entry: Vec<u64>,
    delay: Vec<u64>,
    /// The delays, plus one, of the messages on their way, row by row, and
    /// one more entry for lost messages.
    arriving: Vec<u8>,
    /// Each vehicle's handle point, then the leader's position, at each of
    /// the last `rows` broadcasts, row by row.
    past: Vec<Vec2>,
    /// The formation messages kept in this delivery (one spare entry).
    kept: Vec<Kept>,
    /// The leader's position as sent 0, 1, … `rows - 1` steps ago.
    lead_at: Vec<Vec2>,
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
        let (l, total) = (sender.len(), sender.len() + n);
        let mut held: Vec<Held> =
            sender.iter().map(|&j| Held { x: now.hx[j as usize], y: now.hy[j as usize], sent: tick }).collect();
        held.resize(total, Held { x: leader.x, y: leader.y, sent: tick });
        let lead_go: Vec<u8> =
            formation.leader_offset.iter().map(|d| if d.is_some() { SENDS } else { NO_LINK }).collect();
        let counted = (l + lead_go.iter().filter(|g| **g == SENDS).count()) as u64;
        let rows = comm.delay_max as usize + 1;
        let padded = total.next_multiple_of(PAD);
        let mut go = vec![SENDS; padded];
        go[total..].fill(NO_LINK);
        Links {
            counted,
            sent_sum: counted * tick,
            loss: Loss::of(comm.loss),
            neighbour_sigma: sensing.map_or(0.0, |s| s.neighbour_sigma),
            loss_key: draws::Key::new(seed, Purpose::Message),
            noise_key: draws::Key::new(seed, Purpose::Noise),
            receiver,
            sender,
            lead_go,
            go,
            held,
            state: vec![UP; padded],
            bad: vec![0; padded],
            bad_next: vec![0; padded],
            entry: vec![0; padded],
            delay: vec![0; padded],
            arriving: vec![0; rows * total + 1],
            past: vec![Vec2::zeros(); rows * (n + 1)],
            kept: vec![Kept::default(); l + 1],
            lead_at: vec![Vec2::zeros(); rows],
            rows,
            next_broadcast: 0.0,
            exchanged: tick,
            row: (tick % rows as u64) as usize,
            sent_total: 0,
            delivered_total: 0,
            age_sum: 0,
            age_count: 0,
            lead_dx: vec![0.0; n],
            lead_dy: vec![0.0; n],
            comm,
        }
    }

    /// Whether the links are perfect (no loss, delay, range or slower
    /// broadcast): then, with no vehicle silent, every message arrives at
    /// once and is kept, and [`Links::exchange_perfect`] gives the same
    /// bits as the general passes with none of their machinery.
    fn perfect(&self) -> bool {
        let c = &self.comm;
        c.loss.is_none() && c.delay_max == 0 && c.broadcast_hz.is_none() && c.range.is_none()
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
        self.held.iter().zip(&self.state).map(move |(h, &st)| {
            let state = match st {
                UP => LinkState::Up,
                LOST => LinkState::Lost,
                _ => LinkState::Down,
            };
            (tick.saturating_sub(h.sent), state, Vec2::new(h.x, h.y))
        })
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
        silent: Option<&[bool]>,
    ) {
        let due = time + 1e-9 * dt >= self.next_broadcast;
        if due && silent.is_none() && self.perfect() {
            self.exchange_perfect(tick, time, dt, now, leader, formation);
            return;
        }
        // The row of this tick: the next after the last exchange's, or one
        // division (after a jump in ticks).
        self.row = if tick == self.exchanged + 1 {
            let next = self.row + 1;
            select_unpredictable(next == self.rows, 0, next)
        } else {
            (tick % self.rows as u64) as usize
        };
        if due {
            let period = self.comm.broadcast_hz.map_or(dt, |hz| (1.0 / hz).max(dt));
            self.next_broadcast = (self.next_broadcast + period).max(time + period - 1e-9 * dt);
            let n = formation.len();
            let past = &mut self.past[self.row * (n + 1)..(self.row + 1) * (n + 1)];
            for ((p, &x), &y) in past.iter_mut().zip(&now.hx).zip(&now.hy) {
                *p = Vec2::new(x, y);
            }
            past[n] = leader;
            self.address(now, silent);
            self.send(tick);
        }
        self.exchanged = tick;
        self.deliver(tick, leader, formation);
        // Σ (tick - sent) over the counted links, with Σ sent kept as it changes.
        self.age_sum += self.counted * tick - self.sent_sum;
        self.age_count += self.counted;
    }

    /// [`Links::exchange`] for perfect links at a broadcast (every step,
    /// but for a world whose clock went back) with no vehicle silent: every
    /// link's message sent now is what it holds (a formation link's with
    /// its noise, drawn as delivery draws it), every leader link that
    /// exists holds the leader, and the state the general passes read
    /// (the broadcast clock, the link states, the counts and ages) moves
    /// on as theirs would, so that either may take the next step.
    fn exchange_perfect(
        &mut self,
        tick: u64,
        time: f64,
        dt: f64,
        now: &Kinematics,
        leader: Vec2,
        formation: &Formation,
    ) {
        // One row, and a broadcast a step.
        debug_assert_eq!(self.rows, 1);
        self.row = 0;
        self.next_broadcast = (self.next_broadcast + dt).max(time + dt - 1e-9 * dt);
        self.exchanged = tick;
        let l = self.formation_links();
        let (links, lead) = self.held.split_at_mut(l);
        let (key, sigma) = (self.noise_key, self.neighbour_sigma);
        for (k, (h, &j)) in links.iter_mut().zip(&self.sender).enumerate() {
            let (x, y) = (now.hx[j as usize], now.hy[j as usize]);
            *h = Held { x, y, sent: tick };
            if sigma > 0.0 {
                let (a, b) = draws::normal_pair_of(key.at(k as u64, tick));
                (h.x, h.y) = (x + a * sigma, y + b * sigma);
            }
        }
        let lead_links = lead.iter_mut().zip(&formation.leader_offset);
        for ((h, d), (dx, dy)) in lead_links.zip(self.lead_dx.iter_mut().zip(self.lead_dy.iter_mut())) {
            if d.is_some() {
                *h = Held { x: leader.x, y: leader.y, sent: tick };
            }
            let d = d.unwrap_or_else(Vec2::zeros);
            (*dx, *dy) = (d.x + leader.x - h.x, d.y + leader.y - h.y);
        }
        // Up, as the general passes leave every link here (one that was
        // down while a vehicle was silent is up again).
        self.state.fill(UP);
        self.sent_total += self.counted;
        self.delivered_total += self.counted;
        self.sent_sum = self.counted * tick;
        self.age_count += self.counted;
    }

    /// Whether each link sends: a formation link unless it is out of range
    /// or an end is silent; a leader link to each vehicle that follows the
    /// leader and is not silent. `silent`: each vehicle's radio, when any
    /// is off.
    fn address(&mut self, now: &Kinematics, silent: Option<&[bool]>) {
        let range2 = self.comm.range.map_or(f64::INFINITY, |r| r * r);
        let (l, n) = (self.formation_links(), self.lead_go.len());
        let (formation, lead) = self.go.split_at_mut(l);
        let lead = &mut lead[..n];
        let (receiver, sender) = (&self.receiver[..], &self.sender[..]);
        on_widest(InRange { hx: &now.hx, hy: &now.hy, receiver, sender, range2, go: formation });
        let Some(silent) = silent else {
            lead.copy_from_slice(&self.lead_go);
            return;
        };
        // The silent, rare, after the range, so that its lanes need no byte lookups.
        for ((g, &i), &j) in formation.iter_mut().zip(receiver).zip(sender) {
            if silent[i as usize] | silent[j as usize] {
                *g = IS_DOWN;
            }
        }
        for ((g, &quiet), &go) in lead.iter_mut().zip(silent).zip(&self.lead_go) {
            *g = if quiet && go == SENDS { IS_DOWN } else { go };
        }
    }

    /// Each message of this broadcast lost, or on its way with its delay
    /// (see [`Decide`]), then put in its entry.
    fn send(&mut self, tick: u64) {
        let total = self.held.len();
        let (sent, delivered) = on_widest(Decide {
            key: self.loss_key,
            tick,
            loss: self.loss,
            lo: self.comm.delay_min,
            hi: self.comm.delay_max,
            row: self.row as u64,
            rows: self.rows as u64,
            total: total as u32,
            go: &self.go,
            bad: &self.bad,
            bad_next: &mut self.bad_next,
            entry: &mut self.entry,
            delay: &mut self.delay,
            state: &mut self.state,
        });
        std::mem::swap(&mut self.bad, &mut self.bad_next);
        // The real links' messages: the padding's go nowhere anyway.
        for (&e, &d) in self.entry[..total].iter().zip(&self.delay) {
            // At most MAX_DELAY_STEPS: fits a byte.
            self.arriving[e as usize] = d as u8 + 1;
        }
        self.sent_total += sent;
        self.delivered_total += delivered;
    }

    /// What arrives at `tick`: this tick's row, each message kept by its
    /// link when it is no older than what the link holds (delays may
    /// reorder messages), its value the position it was sent from (plus
    /// its noise), read from the row of the tick it was sent at.
    fn deliver(&mut self, tick: u64, leader: Vec2, formation: &Formation) {
        let (total, l) = (self.held.len(), self.formation_links());
        let stride = total - l + 1;
        let (row, rows) = (self.row, self.rows);
        // The row of `past` of a message `delay` steps old.
        let sent_row = |delay: usize| select_unpredictable(row >= delay, row.wrapping_sub(delay), row + rows - delay);
        let arriving = &mut self.arriving[row * total..(row + 1) * total];
        let (links, lead) = self.held.split_at_mut(l);
        // Formation links: which keep their arrival, listed with no branch.
        let (mut count, mut newer) = (0, 0u64);
        // Each entry read is emptied for the row's next use.
        for (k, (e, h)) in arriving.iter_mut().zip(links.iter_mut()).enumerate() {
            let (keep, delay, sent) = keeps(tick, std::mem::take(e), h.sent);
            newer += sent.wrapping_sub(h.sent) & keep;
            h.sent = (sent & keep) | (h.sent & !keep);
            self.kept[count] = Kept { link: k as u32, delay: delay as u32 };
            count += (keep & 1) as usize;
        }
        let (key, sigma) = (self.noise_key, self.neighbour_sigma);
        for &Kept { link, delay } in &self.kept[..count] {
            let k = link as usize;
            let from = self.past[sent_row(delay as usize) * stride + self.sender[k] as usize];
            let h = &mut links[k];
            (h.x, h.y) = (from.x, from.y);
            if sigma > 0.0 {
                let (a, b) = draws::normal_pair_of(key.at(k as u64, h.sent));
                (h.x, h.y) = (from.x + a * sigma, from.y + b * sigma);
            }
        }
        // Leader links: the leader's position, with no noise, and the
        // offsets each vehicle's step reads.
        for (d, at) in self.lead_at.iter_mut().enumerate() {
            *at = self.past[sent_row(d) * stride + stride - 1];
        }
        let lead_at = &self.lead_at[..];
        let lead_links = arriving[l..].iter_mut().zip(lead).zip(&formation.leader_offset);
        for (((e, h), d), (dx, dy)) in lead_links.zip(self.lead_dx.iter_mut().zip(self.lead_dy.iter_mut())) {
            let (keep, delay, sent) = keeps(tick, std::mem::take(e), h.sent);
            let from = lead_at[delay];
            newer += sent.wrapping_sub(h.sent) & keep;
            *h =
                Held { x: pick(keep, from.x, h.x), y: pick(keep, from.y, h.y), sent: (sent & keep) | (h.sent & !keep) };
            let d = d.unwrap_or_else(Vec2::zeros);
            (*dx, *dy) = (d.x + leader.x - h.x, d.y + leader.y - h.y);
        }
        self.sent_sum += newer;
    }

    /// The bytes it holds on the heap.
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.go.capacity()
            + self.held.capacity() * size_of::<Held>()
            + self.state.capacity()
            + (self.bad.capacity() + self.bad_next.capacity()) * 8
            + self.entry.capacity() * 8
            + self.delay.capacity() * 8
            + (self.receiver.capacity() + self.sender.capacity()) * 4
            + self.lead_go.capacity()
            + (self.lead_dx.capacity() + self.lead_dy.capacity()) * 8
            + self.arriving.capacity()
            + self.past.capacity() * size_of::<Vec2>()
            + self.kept.capacity() * size_of::<Kept>()
            + self.lead_at.capacity() * size_of::<Vec2>()
    }
}

/// Whether a link that holds a value sent at `held` keeps the arrival in
/// its entry `e` at `tick` (all ones when it does), the arrival's delay
/// (0 for an empty entry, which is never kept) and the tick it was sent.
#[inline(always)]
fn keeps(tick: u64, e: u8, held: u64) -> (u64, usize, u64) {
    let delay = usize::from(e.max(1) - 1);
    let sent = tick - delay as u64;
    // All ones when kept: a select by masks, as a branch on it would be
    // mispredicted half the time.
    (u64::from((e != 0) & (sent >= held)).wrapping_neg(), delay, sent)
}

/// This broadcast's loss, burst state and delay of each message, in lanes
/// (as many links at a time as the CPU takes): from one hash a message,
/// its loss from the low 24 bits, its burst state from the next 24 and
/// its delay from the top 16. A message that is not sent keeps its link's
/// burst state and goes, as a lost one does, to the entry nothing reads.
struct Decide<'a> {
    key: draws::Key,
    tick: u64,
    loss: Loss,
    lo: u32,
    hi: u32,
    row: u64,
    rows: u64,
    total: u32,
    go: &'a [u8],
    bad: &'a [u64],
    bad_next: &'a mut [u64],
    entry: &'a mut [u64],
    delay: &'a mut [u64],
    state: &'a mut [u8],
}

impl Kernel for Decide<'_> {
    /// How many were sent, and of those how many not lost.
    type Out = (u64, u64);

    #[inline(always)]
    fn run(self) -> (u64, u64) {
        let Loss { p_gb, p_bg, good, bad: bad_loss } = self.loss;
        let (p_gb, p_bg, good, bad_loss) = (u64::from(p_gb), u64::from(p_bg), u64::from(good), u64::from(bad_loss));
        let nowhere = self.rows * u64::from(self.total);
        let (lo, hi) = (u64::from(self.lo), u64::from(self.hi));
        let (mut sent, mut delivered) = (0u64, 0u64);
        let mask = |b: bool| u64::from(b).wrapping_neg();
        let links = self.go.iter().zip(self.bad).zip(self.bad_next.iter_mut());
        let links = links.zip(self.entry.iter_mut()).zip(self.delay.iter_mut()).zip(self.state.iter_mut());
        for (k, (((((&go, &bad), bad_next), entry), delay), state)) in links.enumerate() {
            let bits = self.key.at(k as u64, self.tick);
            let (u_loss, u_burst) = (bits & 0xFF_FFFF, (bits >> 24) & 0xFF_FFFF);
            let goes = mask(go == SENDS);
            let burst = (bad & mask(u_burst >= p_bg)) | (!bad & mask(u_burst < p_gb));
            // Into another array: a select stored in place becomes a slow
            // masked store.
            *bad_next = (burst & goes) | (bad & !goes);
            let arrives = mask(u_loss >= ((bad_loss & burst) | (good & !burst))) & goes;
            let d = draws::top16_between(bits, lo, hi);
            let mut r = self.row + d;
            r -= self.rows & mask(r >= self.rows);
            // r < rows and total < 2³²: one 32-bit product, exact.
            let e = u64::from(r as u32) * u64::from(self.total) + k as u64;
            *entry = (e & arrives) | (nowhere & !arrives);
            *delay = d;
            // Up, lost, or down; a link that does not exist stays up.
            *state = ((u64::from(LOST) & !arrives & goes) | (u64::from(DOWN) & mask(go == IS_DOWN))) as u8;
            sent += goes & 1;
            delivered += arrives & 1;
        }
        (sent, delivered)
    }
}

/// Whether each formation link is within range.
struct InRange<'a> {
    hx: &'a [f64],
    hy: &'a [f64],
    receiver: &'a [u32],
    sender: &'a [u32],
    range2: f64,
    go: &'a mut [u8],
}

impl Kernel for InRange<'_> {
    type Out = ();
    #[inline(always)]
    fn run(self) {
        for ((g, &i), &j) in self.go.iter_mut().zip(self.receiver).zip(self.sender) {
            let (i, j) = (i as usize, j as usize);
            let (dx, dy) = (self.hx[j] - self.hx[i], self.hy[j] - self.hy[i]);
            *g = if dx * dx + dy * dy > self.range2 { IS_DOWN } else { SENDS };
        }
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

    /// Perfect links with neighbour noise take their own path; it must
    /// leave every bit the general passes would, so that either can take
    /// the next step: through a spell with a vehicle silent (the general
    /// passes), a step with no broadcast due (after the step shortened),
    /// and with a vehicle that does not follow the leader.
    #[test]
    fn perfect_links_hold_what_the_general_passes_would() {
        let mut spec = FormationSpec::circle(6, 3.0, 1, 0.0);
        spec.vehicles[4].leader_offset = None;
        let formation = Formation::new(spec).unwrap();
        let n = formation.len();
        let mut now = Kinematics::zeros(n);
        let sensing = SensingParameters { obstacle_sigma: 0.0, neighbour_sigma: 0.3, miss: 0.0 };
        let mut fast = Links::new(3, None, Some(sensing), 5, &formation, &now, Vec2::new(1.0, 2.0));
        // A range no link is beyond: the general passes, to the same bits.
        let mut general = fast.clone();
        general.comm.range = Some(f64::INFINITY);
        assert!(fast.perfect() && !general.perfect());
        let mut silent = vec![false; n];
        let (mut noised, mut down, mut held_over) = (0, 0, 0);
        for tick in 3..300u64 {
            for i in 0..n {
                let x = (tick as f64 * 0.1 + i as f64).sin() * 4.0;
                now.set(i, VehicleState { x, y: x * 0.5 - 1.0, theta: 0.0, speed: 0.0, omega: 0.0 }, 1.0, 0.0, 0.0);
            }
            silent[2] = (100..150).contains(&tick);
            let quiet = silent.iter().any(|&q| q).then_some(&silent[..]);
            let leader = Vec2::new(tick as f64 * 0.05, 2.0);
            // From tick 200 a shorter step: the first is before the broadcast due.
            let (time, dt) =
                if tick < 200 { (tick as f64 * 0.1, 0.1) } else { (19.9 + (tick - 199) as f64 * 0.03, 0.03) };
            for links in [&mut fast, &mut general] {
                links.exchange(tick, time, dt, &now, leader, &formation, quiet);
            }
            let bits = |l: &Links| {
                let held: Vec<_> = l.held.iter().map(|h| (h.x.to_bits(), h.y.to_bits(), h.sent)).collect();
                let lead: Vec<_> = l.lead_dx.iter().chain(&l.lead_dy).map(|v| v.to_bits()).collect();
                let counts = (l.sent_total, l.delivered_total, l.age_sum, l.age_count, l.sent_sum);
                (held, lead, l.state.clone(), counts, l.next_broadcast.to_bits(), l.row, l.exchanged)
            };
            assert_eq!(bits(&fast), bits(&general), "at tick {tick}");
            let sender = fast.sender[0] as usize;
            noised += usize::from(fast.held[0].x != now.hx[sender]);
            down += fast.state.iter().filter(|&&s| s == DOWN).count();
            held_over += usize::from(fast.held[0].sent != tick);
        }
        assert!(noised > 250, "only {noised} steps had the noise on");
        assert!(down > 0, "the silent spell took no link down");
        assert!(held_over > 0, "no step went without a broadcast");
    }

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
        let total = links.held.len();
        // (arrives at, link, sent at, value)
        let mut list: Vec<(u64, usize, u64, Vec2)> = Vec::new();
        let mut want: Vec<(u64, Vec2)> = links.held[..total].iter().map(|h| (h.sent, Vec2::new(h.x, h.y))).collect();
        let (mut sent, mut not_lost, mut delivered, mut stale, mut shared) = (0, 0, 0, 0, 0);
        for tick in 0..400u64 {
            for i in 0..n {
                let x = tick as f64 + i as f64 / 10.0;
                now.set(i, VehicleState { x, y: -x, theta: 0.0, speed: 0.0, omega: 0.0 }, 1.0, 0.0, 0.0);
            }
            let leader = Vec2::new(tick as f64, 1.0);
            links.exchange(tick, tick as f64, 1.0, &now, leader, &formation, None);
            for (k, state) in links.state[..total].iter().enumerate() {
                sent += 1;
                if *state == UP {
                    not_lost += 1;
                    let bits = links.loss_key.at(k as u64, tick);
                    let delay = draws::top16_between(bits, 1, 4);
                    // What the link carries: its sender's handle point, or the leader's position.
                    let value =
                        links.sender.get(k).map_or(leader, |&j| Vec2::new(now.hx[j as usize], now.hy[j as usize]));
                    list.push((tick + delay, k, tick, value));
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
