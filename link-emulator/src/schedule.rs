//! The pure core of the emulator: given when a packet (UDP) or segment (TCP) reached
//! one end of a link and how big it is, when it comes out of the other end, or that it
//! never does. Deterministic from a seed: the same arrivals give the same fates.
//!
//! TCP is emulated at the byte-stream level, as the application sees it: nothing is
//! dropped (the stream would be corrupt), a lost segment is instead held back until its
//! resend gets through (fast retransmit one round trip later; a lost resend waits for
//! the retransmission timeout, doubling), and the stream stays in order, so one late
//! segment delays all behind it (head-of-line blocking). The round trip is taken as
//! twice this direction's delay, the return path being unknown here. A segment
//! that would arrive during a partition arrives when the partition heals, plus the
//! delay, as a retransmission would. UDP packets are dropped by loss and partitions, and
//! jitter may reorder them.

use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::profile::{LinkProfile, Partition};

/// Largest TCP segment the emulator treats as one unit of loss.
pub const TCP_SEGMENT_BYTES: usize = 1448;

/// What fast retransmit adds to the round trip: the duplicate ACKs of three more segments.
const FAST_RETRANSMIT_SLACK: Duration = Duration::from_millis(3);

/// Retransmissions of one TCP segment before the emulator lets it through anyway, so a
/// loss of 1.0 still terminates (the real sender would give up and reset instead).
const MAX_RETRANSMISSIONS: u32 = 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    Tcp,
    Udp,
}

/// What becomes of one packet or segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Out of the far end at this time since the emulator started.
    Deliver(Duration),
    /// Lost on the way (UDP only).
    Lost,
    /// Sent into a partition (UDP only).
    Partitioned,
}

/// What one direction did, for the report.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DirectionReport {
    pub packets: u64,
    pub bytes: u64,
    pub delivered: u64,
    /// UDP packets lost.
    pub lost: u64,
    /// TCP segments lost and retransmitted (each retransmission counted).
    pub retransmissions: u64,
    /// UDP packets dropped inside a partition.
    pub partitioned: u64,
    /// TCP segments held until a partition healed.
    pub held_by_partition: u64,
    /// Delay applied to delivered traffic (delivery minus arrival), milliseconds.
    pub delay_mean_ms: f64,
    pub delay_max_ms: f64,
    /// The same counts second by second, by arrival time since the emulator started
    /// (entry `i` is second `i`), for plots over time; the first [`TIMELINE_SECONDS`]
    /// only, the totals above count everything.
    pub timeline: Vec<SecondReport>,
}

/// Seconds a direction's timeline keeps: an hour, 56 bytes each.
pub const TIMELINE_SECONDS: usize = 3600;

/// What one direction did in one second (packets by the second they arrived in).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SecondReport {
    pub packets: u64,
    pub delivered: u64,
    pub lost: u64,
    pub retransmissions: u64,
    pub partitioned: u64,
    /// Delay applied to this second's delivered traffic, summed (milliseconds), so
    /// seconds add up; [`SecondReport::delay_mean_ms`] is the mean.
    pub delay_sum_ms: f64,
    pub delay_max_ms: f64,
}

impl SecondReport {
    /// Mean delay applied to this second's delivered traffic, milliseconds (0 if none).
    pub fn delay_mean_ms(&self) -> f64 {
        if self.delivered == 0 {
            0.0
        } else {
            self.delay_sum_ms / self.delivered as f64
        }
    }

    /// Share of this second's transmissions that did not get through, 0..1: UDP
    /// packets lost or sent into a partition, and TCP segments' lost sends (each
    /// retransmission is a send that was lost).
    pub fn loss_share(&self) -> f64 {
        let sends = self.packets + self.retransmissions;
        if sends == 0 {
            0.0
        } else {
            (self.lost + self.partitioned + self.retransmissions) as f64 / sends as f64
        }
    }

    /// Adds `other`'s counts (another connection's same second).
    pub fn add(&mut self, other: &SecondReport) {
        self.packets += other.packets;
        self.delivered += other.delivered;
        self.lost += other.lost;
        self.retransmissions += other.retransmissions;
        self.partitioned += other.partitioned;
        self.delay_sum_ms += other.delay_sum_ms;
        self.delay_max_ms = self.delay_max_ms.max(other.delay_max_ms);
    }
}

/// One direction of a link: its profile, its random stream and what is in flight.
#[derive(Debug, Clone)]
pub struct Schedule {
    profile: LinkProfile,
    transport: Transport,
    rng: ChaCha8Rng,
    /// TCP: the latest delivery so far (the stream stays in order).
    last_delivery: Duration,
    /// When the link's capacity is next free.
    link_free: Duration,
    report: DirectionReport,
    delay_sum_s: f64,
}

impl Schedule {
    /// `profile` must have been validated.
    pub fn new(profile: LinkProfile, transport: Transport, seed: u64) -> Self {
        Self {
            profile,
            transport,
            rng: ChaCha8Rng::seed_from_u64(seed),
            last_delivery: Duration::ZERO,
            link_free: Duration::ZERO,
            report: DirectionReport::default(),
            delay_sum_s: 0.0,
        }
    }

    pub fn profile(&self) -> &LinkProfile {
        &self.profile
    }

    /// The fate of `bytes` arriving at `arrived`, with `extra` partitions (ordered by
    /// start or not) on top of the profile's own. TCP callers pass at most
    /// [`TCP_SEGMENT_BYTES`] at a time.
    pub fn admit(&mut self, arrived: Duration, bytes: usize, extra: &[Partition]) -> Fate {
        let before = (self.report.lost, self.report.retransmissions, self.report.partitioned);
        self.report.packets += 1;
        self.report.bytes += bytes as u64;
        let p = &self.profile;
        // Serialisation on a limited link: the packet leaves once the link is free.
        let departs = match p.bandwidth_bps {
            Some(bps) => {
                let start = self.link_free.max(arrived);
                self.link_free = start + Duration::from_secs_f64(bytes as f64 * 8.0 / bps);
                self.link_free
            }
            None => arrived,
        };
        let jitter = if p.jitter_ms > 0.0 { self.rng.random_range(-p.jitter_ms..=p.jitter_ms) } else { 0.0 };
        let one_way = Duration::from_secs_f64(((p.delay_ms + jitter).max(0.0)) * 1e-3);
        let delay = Duration::from_secs_f64(p.delay_ms * 1e-3);
        let lost = |rng: &mut ChaCha8Rng, loss: f64| loss > 0.0 && rng.random_bool(loss);
        let fate = match self.transport {
            Transport::Udp => {
                let at = departs + one_way;
                if lost(&mut self.rng, p.loss) {
                    self.report.lost += 1;
                    Fate::Lost
                } else if in_partition(&p.partitions, extra, departs).is_some()
                    || in_partition(&p.partitions, extra, at).is_some()
                {
                    self.report.partitioned += 1;
                    Fate::Partitioned
                } else {
                    Fate::Deliver(at)
                }
            }
            Transport::Tcp => {
                let mut sent = departs;
                // Fast retransmit: one round trip plus the few segments' worth of
                // duplicate ACKs it needs.
                let mut resend_after = 2 * delay + FAST_RETRANSMIT_SLACK;
                let mut rto = Duration::from_secs_f64(p.min_rto_ms * 1e-3);
                let mut tries = 0;
                while tries < MAX_RETRANSMISSIONS && lost(&mut self.rng, p.loss) {
                    self.report.retransmissions += 1;
                    sent += resend_after;
                    resend_after = rto;
                    rto *= 2;
                    tries += 1;
                }
                let mut at = sent + one_way;
                // Bounded: each step moves past one partition's end.
                for _ in 0..=(p.partitions.len() + extra.len()) {
                    let Some(end) =
                        in_partition(&p.partitions, extra, at).or_else(|| in_partition(&p.partitions, extra, sent))
                    else {
                        break;
                    };
                    self.report.held_by_partition += 1;
                    sent = end;
                    at = end + delay;
                }
                at = at.max(self.last_delivery);
                self.last_delivery = at;
                Fate::Deliver(at)
            }
        };
        if let Fate::Deliver(at) = fate {
            let applied = at.saturating_sub(arrived).as_secs_f64();
            self.report.delivered += 1;
            self.delay_sum_s += applied;
            self.report.delay_mean_ms = self.delay_sum_s / self.report.delivered as f64 * 1e3;
            self.report.delay_max_ms = self.report.delay_max_ms.max(applied * 1e3);
        }
        let second = arrived.as_secs() as usize;
        if second < TIMELINE_SECONDS {
            let timeline = &mut self.report.timeline;
            if timeline.len() <= second {
                timeline.resize(second + 1, SecondReport::default());
            }
            let bin = &mut timeline[second];
            bin.packets += 1;
            bin.lost += self.report.lost - before.0;
            bin.retransmissions += self.report.retransmissions - before.1;
            bin.partitioned += self.report.partitioned - before.2;
            if let Fate::Deliver(at) = fate {
                let applied_ms = at.saturating_sub(arrived).as_secs_f64() * 1e3;
                bin.delivered += 1;
                bin.delay_sum_ms += applied_ms;
                bin.delay_max_ms = bin.delay_max_ms.max(applied_ms);
            }
        }
        fate
    }

    pub fn report(&self) -> &DirectionReport {
        &self.report
    }
}

/// The end of the partition containing `t`, if any.
fn in_partition(own: &[Partition], extra: &[Partition], t: Duration) -> Option<Duration> {
    own.iter().chain(extra).filter(|p| p.contains(t)).map(Partition::end).max()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn a_plain_delay_is_added_exactly() {
        let mut s = Schedule::new(LinkProfile::delayed(50.0, 0.0), Transport::Udp, 1);
        assert_eq!(s.admit(ms(10), 100, &[]), Fate::Deliver(ms(60)));
        let mut s = Schedule::new(LinkProfile::delayed(50.0, 0.0), Transport::Tcp, 1);
        assert_eq!(s.admit(ms(10), 100, &[]), Fate::Deliver(ms(60)));
        assert_eq!(s.report().delay_max_ms, 50.0);
    }

    #[test]
    fn udp_loss_drops_about_the_configured_share() {
        let profile = LinkProfile { loss: 0.2, ..Default::default() };
        let mut s = Schedule::new(profile, Transport::Udp, 7);
        let lost = (0..20_000).filter(|i| s.admit(ms(*i), 100, &[]) == Fate::Lost).count();
        assert!((3_600..4_400).contains(&lost), "{lost} of 20000 lost at 20 %");
        assert_eq!(s.report().lost as usize, lost);
    }

    #[test]
    fn a_lost_tcp_segment_is_resent_a_round_trip_later_and_holds_up_the_stream() {
        let profile = LinkProfile { delay_ms: 10.0, loss: 0.5, ..Default::default() };
        // Lost once: one round trip (20 ms) and the slack later, then the 10 ms delay.
        let mut once = Schedule::new(LinkProfile { loss: 1.0, ..profile.clone() }, Transport::Tcp, 1);
        let first = once.admit(ms(0), 100, &[]);
        // Lost every time: 23 ms, then RTOs of 200, 400, ... ms (8 resends in all).
        let all: u64 = 23 + (0..7).map(|k| 200u64 << k).sum::<u64>();
        assert_eq!(first, Fate::Deliver(ms(all + 10)));
        let mut s = Schedule::new(profile, Transport::Tcp, 3);
        let fates: Vec<_> = (0..200).map(|i| s.admit(ms(i), 100, &[])).collect();
        let at = |f: &Fate| match f {
            Fate::Deliver(t) => *t,
            other => panic!("TCP never drops: {other:?}"),
        };
        assert!(s.report().retransmissions > 50);
        assert!(fates.windows(2).all(|w| at(&w[1]) >= at(&w[0])), "in order");
        assert!(fates.iter().any(|f| at(f) >= ms(230)), "some resends were lost again and waited a 200 ms RTO");
    }

    #[test]
    fn nothing_crosses_a_partition() {
        let cut = Partition { start_s: 1.0, duration_s: 2.0 };
        let profile = LinkProfile { delay_ms: 20.0, partitions: vec![cut], ..Default::default() };
        let mut udp = Schedule::new(profile.clone(), Transport::Udp, 1);
        assert_eq!(udp.admit(ms(1500), 10, &[]), Fate::Partitioned);
        assert_eq!(udp.admit(ms(990), 10, &[]), Fate::Partitioned, "would land inside");
        assert_eq!(udp.admit(ms(3000), 10, &[]), Fate::Deliver(ms(3020)));
        let mut tcp = Schedule::new(profile, Transport::Tcp, 1);
        assert_eq!(tcp.admit(ms(1500), 10, &[]), Fate::Deliver(ms(3020)), "held until it heals");
        assert_eq!(tcp.report().held_by_partition, 1);
        // A partition decided at run time counts the same.
        let mut tcp = Schedule::new(LinkProfile::default(), Transport::Tcp, 1);
        assert_eq!(tcp.admit(ms(1500), 10, &[cut]), Fate::Deliver(ms(3000)));
    }

    #[test]
    fn the_timeline_puts_each_packet_in_its_second_and_adds_up_to_the_totals() {
        // 10 % loss, and a partition over seconds 2 and 3: 100 packets a second for 5 s.
        let cut = Partition { start_s: 2.0, duration_s: 2.0 };
        let profile = LinkProfile { delay_ms: 20.0, loss: 0.1, partitions: vec![cut], ..Default::default() };
        let mut s = Schedule::new(profile, Transport::Udp, 5);
        for i in 0..500 {
            s.admit(ms(i * 10), 100, &[]);
        }
        let r = s.report();
        assert_eq!(r.timeline.len(), 5);
        assert!(r.timeline.iter().all(|second| second.packets == 100));
        let sum = |f: fn(&SecondReport) -> u64| r.timeline.iter().map(f).sum::<u64>();
        assert_eq!(sum(|t| t.delivered), r.delivered);
        assert_eq!(sum(|t| t.lost), r.lost);
        assert_eq!(sum(|t| t.partitioned), r.partitioned);
        // Seconds 2 and 3 lie in the partition (the last 20 ms of second 1 would land in it).
        assert_eq!(r.timeline[2].delivered + r.timeline[3].delivered, 0);
        assert_eq!(r.timeline[2].loss_share(), 1.0);
        assert!((0.03..0.2).contains(&r.timeline[0].loss_share()), "{:?}", r.timeline[0]);
        assert!(r.timeline[4].delivered > 0 && (r.timeline[4].delay_mean_ms() - 20.0).abs() < 1e-9);
        // Beyond the timeline's hour, packets count in the totals only.
        s.admit(Duration::from_secs(TIMELINE_SECONDS as u64 + 5), 100, &[]);
        assert_eq!(s.report().timeline.len(), 5);
        assert_eq!(s.report().packets, 501);
    }

    #[test]
    fn bandwidth_queues_packets_behind_each_other() {
        // 1 Mbit/s: 1250 bytes take 10 ms on the wire.
        let profile = LinkProfile { bandwidth_bps: Some(1e6), ..Default::default() };
        let mut s = Schedule::new(profile, Transport::Udp, 1);
        assert_eq!(s.admit(ms(0), 1250, &[]), Fate::Deliver(ms(10)));
        assert_eq!(s.admit(ms(0), 1250, &[]), Fate::Deliver(ms(20)));
        assert_eq!(s.admit(ms(100), 1250, &[]), Fate::Deliver(ms(110)));
    }

    proptest! {
        #[test]
        fn the_same_seed_gives_the_same_fates_and_delays_stay_in_bounds(
            seed in any::<u64>(),
            delay in 0.0f64..300.0,
            jitter in 0.0f64..50.0,
            loss in 0.0f64..0.3,
            gaps in proptest::collection::vec(0u64..5_000, 1..200),
            tcp in any::<bool>(),
        ) {
            let transport = if tcp { Transport::Tcp } else { Transport::Udp };
            let profile = LinkProfile { delay_ms: delay, jitter_ms: jitter, loss, ..Default::default() };
            let mut a = Schedule::new(profile.clone(), transport, seed);
            let mut b = Schedule::new(profile, transport, seed);
            let mut t = Duration::ZERO;
            let mut last = Duration::ZERO;
            for gap in gaps {
                t += Duration::from_micros(gap);
                let fate = a.admit(t, 500, &[]);
                prop_assert_eq!(fate, b.admit(t, 500, &[]));
                if let Fate::Deliver(at) = fate {
                    let early = Duration::from_secs_f64(((delay - jitter).max(0.0)) * 1e-3);
                    prop_assert!(at + Duration::from_nanos(1) >= t + early, "never before delay - jitter");
                    if tcp {
                        prop_assert!(at >= last, "TCP stays in order");
                        last = at;
                    } else {
                        let late = Duration::from_secs_f64((delay + jitter) * 1e-3);
                        prop_assert!(at <= t + late + Duration::from_nanos(1), "UDP: never after delay + jitter");
                    }
                }
            }
        }
    }
}
