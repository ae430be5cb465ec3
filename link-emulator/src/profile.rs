//! What one direction of an emulated link does to traffic: delay, jitter, loss,
//! bandwidth and partitions, validated so that a typo cannot silently mean "perfect".

use std::time::Duration;

use serde::{Deserialize, Serialize};

/// Conditions of one direction of a link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkProfile {
    /// One-way delay added to everything, milliseconds.
    #[serde(default)]
    pub delay_ms: f64,
    /// Uniform jitter around the delay, milliseconds: each packet gets
    /// `delay ± U(0, jitter)`, never below zero.
    #[serde(default)]
    pub jitter_ms: f64,
    /// Probability that a packet (UDP) or a segment (TCP) is lost, 0..1. A lost TCP
    /// segment is resent one round trip later (fast retransmit: the duplicate ACKs of the
    /// segments behind it take that long to come back), a resend that is lost again after
    /// `min_rto_ms`, doubling; it holds up everything behind it, as a real stream does.
    #[serde(default)]
    pub loss: f64,
    /// Retransmission timeout of the emulated TCP sender for a lost resend,
    /// milliseconds (Linux: 200).
    #[serde(default = "default_min_rto_ms")]
    pub min_rto_ms: f64,
    /// Link capacity, bits per second; none: unlimited.
    #[serde(default)]
    pub bandwidth_bps: Option<f64>,
    /// Windows in which nothing gets through.
    #[serde(default)]
    pub partitions: Vec<Partition>,
}

fn default_min_rto_ms() -> f64 {
    200.0
}

impl Default for LinkProfile {
    fn default() -> Self {
        Self {
            delay_ms: 0.0,
            jitter_ms: 0.0,
            loss: 0.0,
            min_rto_ms: default_min_rto_ms(),
            bandwidth_bps: None,
            partitions: Vec::new(),
        }
    }
}

/// A window, counted from the emulator's start, in which the link passes nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Partition {
    pub start_s: f64,
    pub duration_s: f64,
}

impl Partition {
    pub fn start(&self) -> Duration {
        Duration::from_secs_f64(self.start_s)
    }

    pub fn end(&self) -> Duration {
        Duration::from_secs_f64(self.start_s + self.duration_s)
    }

    pub fn contains(&self, t: Duration) -> bool {
        t >= self.start() && t < self.end()
    }
}

/// A profile value out of range, named.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value} is out of range: {expected}")]
pub struct ProfileError {
    pub field: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl LinkProfile {
    /// Checks every value; the first one out of range is named.
    pub fn validate(&self) -> Result<(), ProfileError> {
        let check = |field, value: f64, ok: bool, expected| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(ProfileError { field, value, expected })
            }
        };
        check("delay_ms", self.delay_ms, (0.0..=10_000.0).contains(&self.delay_ms), "0..=10000 ms")?;
        check("jitter_ms", self.jitter_ms, (0.0..=10_000.0).contains(&self.jitter_ms), "0..=10000 ms")?;
        check("loss", self.loss, (0.0..=1.0).contains(&self.loss), "a probability, 0..=1")?;
        check("min_rto_ms", self.min_rto_ms, (1.0..=10_000.0).contains(&self.min_rto_ms), "1..=10000 ms")?;
        if let Some(bps) = self.bandwidth_bps {
            check("bandwidth_bps", bps, bps >= 1_000.0, "at least 1000 bit/s")?;
        }
        for p in &self.partitions {
            check("partitions.start_s", p.start_s, p.start_s >= 0.0, "at least 0 s")?;
            check(
                "partitions.duration_s",
                p.duration_s,
                p.duration_s > 0.0 && p.duration_s <= 3600.0,
                "0 < s <= 3600",
            )?;
        }
        Ok(())
    }

    /// A profile with only a delay and jitter.
    pub fn delayed(delay_ms: f64, jitter_ms: f64) -> Self {
        Self { delay_ms, jitter_ms, ..Default::default() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_values_are_named() {
        let bad = LinkProfile { loss: 1.5, ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "loss");
        let bad = LinkProfile { delay_ms: f64::NAN, ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "delay_ms");
        let bad = LinkProfile { partitions: vec![Partition { start_s: 1.0, duration_s: 0.0 }], ..Default::default() };
        assert_eq!(bad.validate().unwrap_err().field, "partitions.duration_s");
        assert!(LinkProfile::delayed(150.0, 10.0).validate().is_ok());
    }

    #[test]
    fn unknown_keys_are_refused() {
        let err = toml::from_str::<LinkProfile>("delay_ms = 5\nlos = 0.1\n").unwrap_err();
        assert!(err.to_string().contains("los"), "{err}");
    }
}
