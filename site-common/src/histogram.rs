//! Durations summarised in fixed memory: bins of one width up to a limit, one more bin
//! for anything longer, and the exact maximum, so a session of any length (a follower's
//! cycle times, a leader's send intervals) reports its quantiles without keeping its
//! samples, and adding one never allocates.

/// A histogram of durations in seconds.
#[derive(Debug, Clone)]
pub struct TimeHistogram {
    bin_s: f64,
    bins: Vec<u64>,
    count: u64,
    max_s: f64,
}

impl TimeHistogram {
    /// Bins of `bin_s` seconds up to `limit_s`; longer durations share the last bin (their
    /// maximum stays exact). Both must be positive, `bin_s` at most `limit_s`.
    pub fn new(bin_s: f64, limit_s: f64) -> Self {
        assert!(bin_s > 0.0 && limit_s >= bin_s, "bins of {bin_s} s up to {limit_s} s");
        let bins = (limit_s / bin_s).round() as usize;
        Self { bin_s, bins: vec![0; bins + 1], count: 0, max_s: 0.0 }
    }

    pub fn add(&mut self, seconds: f64) {
        let last = self.bins.len() - 1;
        let bin = ((seconds.max(0.0) / self.bin_s) as usize).min(last);
        self.bins[bin] += 1;
        self.count += 1;
        self.max_s = self.max_s.max(seconds);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// The longest duration added (0 when empty).
    pub fn max_s(&self) -> f64 {
        self.max_s
    }

    /// Quantile `q` (0..=1): the upper edge of the bin holding it, never above the
    /// maximum, so it never reads shorter than what was measured; `None` when empty.
    pub fn quantile_s(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((self.count - 1) as f64 * q.clamp(0.0, 1.0)).round() as u64;
        let last = self.bins.len() - 1;
        let mut seen = 0;
        for (i, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen > rank {
                return Some(if i == last { self.max_s } else { ((i + 1) as f64 * self.bin_s).min(self.max_s) });
            }
        }
        Some(self.max_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_the_upper_edge_of_their_bin_and_never_above_the_maximum() {
        let mut h = TimeHistogram::new(1e-6, 0.1);
        assert_eq!(h.quantile_s(0.5), None);
        for us in 1..=100 {
            h.add(us as f64 * 1e-6 + 2e-7);
        }
        assert_eq!(h.count(), 100);
        let median = h.quantile_s(0.5).unwrap();
        assert!((median - 52e-6).abs() < 1e-12, "{median}: the 51st of 100, 51.2 us, in the bin up to 52 us");
        let p99 = h.quantile_s(0.99).unwrap();
        assert!((p99 - 100e-6).abs() < 1e-12, "{p99}: the 99th, 99.2 us, in the bin up to 100 us");
        // The largest's bin reaches 101 us: clamped to the 100.2 us measured.
        assert_eq!(h.quantile_s(1.0), Some(h.max_s()));
        assert!((h.max_s() - 100.2e-6).abs() < 1e-12);
    }

    #[test]
    fn durations_past_the_limit_keep_their_exact_maximum() {
        let mut h = TimeHistogram::new(1e-7, 0.01);
        h.add(3e-6);
        h.add(0.25);
        assert_eq!(h.max_s(), 0.25);
        assert_eq!(h.quantile_s(1.0), Some(0.25));
        assert!((h.quantile_s(0.0).unwrap() - 3.1e-6).abs() < 1e-12);
    }
}
