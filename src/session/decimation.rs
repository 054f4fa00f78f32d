//! The one rule for which states a consumer at a rate gets: of a source
//! ticking at `T` Hz, a consumer at `R` Hz takes every `k`-th tick, with
//! `k = max(1, round(T / R))`, so that what it gets is evenly spaced in
//! sim time. The hub's viewers, the WebSocket writers and the recordings
//! all decimate by it.

/// Every `k`-th tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decimation {
    k: u64,
}

impl Decimation {
    /// For a consumer at `rate_hz` of ticks at `tick_rate_hz`.
    pub fn new(tick_rate_hz: f64, rate_hz: f64) -> Self {
        let k = (tick_rate_hz / rate_hz).round();
        // NaN and anything below one mean every tick; `as` saturates above.
        Decimation { k: if k >= 1.0 { k as u64 } else { 1 } }
    }

    /// Ticks between the states taken.
    pub fn every(&self) -> u64 {
        self.k
    }

    /// Whether `tick` is one of the taken ticks.
    pub fn takes(&self, tick: u64) -> bool {
        tick.is_multiple_of(self.k)
    }

    /// For a consumer that last took `last` and is offered `tick` (ticks
    /// may have gone by unseen): whether it is due, and how many taken ticks
    /// it missed in between. A tick before `last` (a session started again
    /// from a description) is always due.
    pub fn due_since(&self, last: u64, tick: u64) -> (bool, u64) {
        if tick < last {
            return (true, 0);
        }
        let crossed = tick / self.k - last / self.k;
        (crossed > 0, crossed.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn takes_every_kth_tick_and_counts_the_missed_ones() {
        let d = Decimation::new(50.0, 25.0);
        assert_eq!(d.every(), 2);
        assert!(d.takes(4) && !d.takes(5));
        assert_eq!(d.due_since(4, 5), (false, 0));
        assert_eq!(d.due_since(4, 6), (true, 0));
        assert_eq!(d.due_since(4, 11), (true, 2));
        assert_eq!(d.due_since(9, 3), (true, 0));
        // Faster than the source, or nonsense: every tick.
        assert_eq!(Decimation::new(10.0, 1_000.0).every(), 1);
        assert_eq!(Decimation::new(f64::NAN, 1.0).every(), 1);
        assert_eq!(Decimation::new(500.0, 10.0).every(), 50);
    }
}
