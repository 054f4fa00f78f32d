//! Token buckets: a client may send `rate` commands per second on average,
//! in bursts of up to twice that. The keyed form bounds its own size.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::Mutex;
use std::time::Instant;

/// One client's bucket.
#[derive(Debug, Clone, Copy)]
pub struct TokenBucket {
    rate: f64,
    burst: f64,
    tokens: f64,
    last: Instant,
}

impl TokenBucket {
    pub fn new(rate: f64) -> Self {
        let burst = (2.0 * rate).max(1.0);
        TokenBucket { rate, burst, tokens: burst, last: Instant::now() }
    }

    /// Takes a token if there is one.
    pub fn allow(&mut self) -> bool {
        self.allow_at(Instant::now())
    }

    fn allow_at(&mut self, now: Instant) -> bool {
        let elapsed = now.saturating_duration_since(self.last).as_secs_f64();
        self.last = now;
        self.tokens = (self.tokens + elapsed * self.rate).min(self.burst);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    fn is_full_at(&self, now: Instant) -> bool {
        self.tokens + now.saturating_duration_since(self.last).as_secs_f64() * self.rate >= self.burst
    }
}

/// Buckets by key (an HTTP client's address).
pub struct RateLimiter<K> {
    rate: f64,
    /// A std mutex: held for a map lookup only.
    buckets: Mutex<HashMap<K, TokenBucket>>,
}

/// Past this many keys, buckets that have refilled are forgotten (a full
/// bucket is the same as a new one).
const MAX_KEYS: usize = 10_000;

impl<K: Hash + Eq + Copy> RateLimiter<K> {
    pub fn new(rate: f64) -> Self {
        RateLimiter { rate, buckets: Mutex::new(HashMap::new()) }
    }

    pub fn allow(&self, key: K) -> bool {
        let now = Instant::now();
        let mut map = self.buckets.lock().expect("rate limiter lock");
        if map.len() >= MAX_KEYS && !map.contains_key(&key) {
            map.retain(|_, b| !b.is_full_at(now));
            if map.len() >= MAX_KEYS {
                // Every tracked client is busy; refuse newcomers rather than grow.
                return false;
            }
        }
        map.entry(key).or_insert_with(|| TokenBucket::new(self.rate)).allow_at(now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn bucket_allows_a_burst_then_the_rate() {
        let t0 = Instant::now();
        let mut b = TokenBucket { rate: 10.0, burst: 20.0, tokens: 20.0, last: t0 };
        assert_eq!((0..25).filter(|_| b.allow_at(t0)).count(), 20);
        // Half a second later, five more.
        let t1 = t0 + Duration::from_millis(500);
        assert_eq!((0..25).filter(|_| b.allow_at(t1)).count(), 5);
    }
}
