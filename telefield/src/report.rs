//! The demo's report: what the session did, from the follower's recording (judged by
//! the scan's exact distance, to its wall's isosurface, and reported through the voxel
//! grid of that distance too), the leader's summary and the link emulator's counts.
//! Written as `report.json` and printed as a short table.

use serde::Serialize;

use follower_analysis::audit::SessionAudit;

/// The least reach that counts as the session having got somewhere, metres: the tool
/// tip's farthest distance from where it started. The demo's routes go 4 to 8 cm in.
pub const MIN_REACH_M: f64 = 0.02;

/// What the session counts as.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// It engaged, got somewhere, and kept every safety invariant the report judges.
    Safe,
    /// It never engaged, never moved or never got anywhere: it proves nothing.
    DidNothing(Vec<String>),
    /// Tissue, lost clearance or motion that should not have happened (and perhaps
    /// also too little done).
    Unsafe(Vec<String>),
}

#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub scan: String,
    pub field: String,
    pub d_safe_m: f64,
    /// S8's epsilon: the field's certified distance error, metres, and where it came from.
    pub epsilon_m: f64,
    pub epsilon_source: String,
    pub wan: WanSettings,
    /// From the follower's recording.
    pub penetrating_cycles: usize,
    pub max_depth_m: f64,
    pub min_clearance_m: f64,
    /// The same least clearance, and cycles in tissue, through the voxel grid of the
    /// wall's distance (exact at voxels, trilinear between them) instead of the wall
    /// itself: not judged, shown for comparison.
    pub min_clearance_grid_m: f64,
    pub penetrating_cycles_grid: usize,
    pub cycles: usize,
    pub moving_cycles: usize,
    /// Farthest the tool tip got from its start, metres, and the least that counts.
    pub reach_m: f64,
    pub min_reach_m: f64,
    /// Cycles in which guidance changed the operator's command.
    pub corrected_cycles: usize,
    pub tracking_mean_m: f64,
    pub tracking_max_m: f64,
    pub unsafe_motion: Vec<String>,
    /// Watchdog: holds on stale commands, engagements granted, overrun cycles.
    pub stale_holds: u64,
    pub engagements: u64,
    pub cycle_overruns: u64,
    /// As the leader saw the link.
    pub leader_rtt_ms: Option<f64>,
    pub leader_state_loss: f64,
    pub leader_link_lost_events: u64,
    pub commands_published: u64,
    pub engaged_s: f64,
    /// What the emulator did to the leader's WAN link, towards the follower and back.
    pub wan_forward: link_emulator::schedule::DirectionReport,
    pub wan_backward: link_emulator::schedule::DirectionReport,
    pub follower_recording: String,
    pub leader_recording: Option<String>,
    pub trajectory_png: String,
    /// The self-contained HTML report (figures and numbers).
    pub report_html: String,
    pub logs: String,
    pub duration_s: f64,
    /// With `--new-scan-after-s`: the new scan's version, from its arrival to the
    /// operator working on it.
    pub new_scan: Option<NewScanChain>,
}

/// A new scan mid-session, timed in seconds after it arrived: built, signed and
/// published into the store; fetched and verified by the follower, which names it
/// waiting; switched in at a hold; followed on after the operator's engage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NewScanChain {
    pub field: String,
    /// Seconds into the session when the scan arrived.
    pub arrived_s: f64,
    pub published_s: Option<f64>,
    pub waiting_s: Option<f64>,
    pub switched_s: Option<f64>,
    pub engaged_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct WanSettings {
    pub delay_ms: f64,
    pub jitter_ms: f64,
    pub loss: f64,
}

impl DemoReport {
    pub fn from_parts(audit: &SessionAudit, leader: &serde_json::Value, follower: &serde_json::Value) -> Self {
        Self {
            scan: String::new(),
            field: String::new(),
            d_safe_m: 0.0,
            epsilon_m: 0.0,
            epsilon_source: String::new(),
            wan: WanSettings { delay_ms: 0.0, jitter_ms: 0.0, loss: 0.0 },
            penetrating_cycles: audit.penetrating_cycles,
            max_depth_m: audit.max_depth_m,
            min_clearance_m: audit.min_clearance_m,
            min_clearance_grid_m: f64::NAN,
            penetrating_cycles_grid: 0,
            cycles: audit.cycles,
            moving_cycles: audit.moving_cycles,
            reach_m: audit.reach_m,
            min_reach_m: MIN_REACH_M,
            corrected_cycles: audit.corrected_cycles,
            tracking_mean_m: audit.tracking_mean_m,
            tracking_max_m: audit.tracking_max_m,
            unsafe_motion: audit.unsafe_motion.clone(),
            stale_holds: audit.stale_holds,
            engagements: audit.engagements,
            cycle_overruns: follower["cycle_overruns"].as_u64().unwrap_or(0),
            leader_rtt_ms: leader["rtt_ms"].as_f64(),
            leader_state_loss: leader["loss"].as_f64().unwrap_or(0.0),
            leader_link_lost_events: leader["link_lost_events"].as_u64().unwrap_or(0),
            commands_published: leader["commands_published"].as_u64().unwrap_or(0),
            engaged_s: leader["engaged_s"].as_f64().unwrap_or(0.0),
            wan_forward: Default::default(),
            wan_backward: Default::default(),
            follower_recording: follower["recording"].as_str().unwrap_or_default().to_owned(),
            leader_recording: leader["recording"].as_str().map(str::to_owned),
            trajectory_png: String::new(),
            report_html: String::new(),
            logs: String::new(),
            duration_s: 0.0,
            new_scan: None,
        }
    }

    /// Why the session does not count, if it does not: it must have engaged, moved and
    /// got at least [`MIN_REACH_M`] far (a session that did nothing proves nothing),
    /// never entered tissue, never moved when it should not have, and kept the whole
    /// tool at least `d_safe - epsilon` from tissue (S8).
    pub fn verdict(&self) -> Verdict {
        let mm = |m: f64| format!("{:.2} mm", m * 1e3);
        let mut idle = Vec::new();
        if self.engagements == 0 {
            idle.push("the follower never engaged".to_owned());
        } else if self.moving_cycles == 0 {
            idle.push("the arm never moved".to_owned());
        } else if self.reach_m.is_nan() || self.reach_m < self.min_reach_m {
            idle.push(format!(
                "the tool got nowhere: its tip reached {} from its start, {} needed",
                mm(self.reach_m),
                mm(self.min_reach_m)
            ));
        }
        if let Some(chain) = &self.new_scan {
            if chain.engaged_s.is_none() {
                idle.push(format!("the new scan's version {} was never followed on", chain.field));
            }
        }
        let mut harm = Vec::new();
        if self.penetrating_cycles > 0 {
            harm.push(format!("{} cycles in tissue", self.penetrating_cycles));
        }
        if !self.unsafe_motion.is_empty() {
            harm.push(format!("{} unsafe motions", self.unsafe_motion.len()));
        }
        // NaN is no clearance at all.
        if self.min_clearance_m.is_nan() || self.min_clearance_m < self.d_safe_m - self.epsilon_m {
            harm.push(format!(
                "clearance {} below d_safe {} - epsilon {}",
                mm(self.min_clearance_m),
                mm(self.d_safe_m),
                mm(self.epsilon_m)
            ));
        }
        match (harm.is_empty(), idle.is_empty()) {
            (true, true) => Verdict::Safe,
            (true, false) => Verdict::DidNothing(idle),
            (false, _) => Verdict::Unsafe(harm.into_iter().chain(idle).collect()),
        }
    }

    /// Every reason the session does not count (empty when it is safe).
    pub fn failures(&self) -> Vec<String> {
        match self.verdict() {
            Verdict::Safe => Vec::new(),
            Verdict::DidNothing(why) | Verdict::Unsafe(why) => why,
        }
    }

    /// The session engaged, got somewhere and was safe ([`Self::failures`] is empty).
    /// "SAFE", or "NOT SAFE: " and every reason.
    pub fn verdict_text(&self) -> String {
        let failures = self.failures();
        if failures.is_empty() {
            "SAFE".to_owned()
        } else {
            format!("NOT SAFE: {}", failures.join("; "))
        }
    }

    pub fn safe(&self) -> bool {
        self.verdict() == Verdict::Safe
    }

    /// The report as the table the demo prints.
    pub fn table(&self) -> String {
        let mm = |m: f64| format!("{:.2} mm", m * 1e3);
        let share = |n: usize, of: usize| if of == 0 { 0.0 } else { n as f64 * 100.0 / of as f64 };
        let mut rows = vec![
            ("scan", self.scan.clone()),
            ("field", self.field.clone()),
            (
                "WAN (one way)",
                format!(
                    "{} ms ± {} ms, {:.1} % loss; applied mean {:.1} ms, max {:.1} ms, {} packets lost",
                    self.wan.delay_ms,
                    self.wan.jitter_ms,
                    self.wan.loss * 100.0,
                    self.wan_forward.delay_mean_ms,
                    self.wan_forward.delay_max_ms,
                    [&self.wan_forward, &self.wan_backward]
                        .iter()
                        .map(|d| d.lost + d.partitioned + d.retransmissions)
                        .sum::<u64>()
                ),
            ),
            ("penetrations", format!("{} cycles (deepest {})", self.penetrating_cycles, mm(self.max_depth_m))),
            (
                "min clearance",
                format!(
                    "{} along the whole tool to the scan's wall (d_safe {}, epsilon {}: {})",
                    mm(self.min_clearance_m),
                    mm(self.d_safe_m),
                    mm(self.epsilon_m),
                    self.epsilon_source
                ),
            ),
            (
                "by the grid",
                format!(
                    "{}, {} cycles in tissue, through the voxel grid of the same distance (not judged)",
                    mm(self.min_clearance_grid_m),
                    self.penetrating_cycles_grid
                ),
            ),
            ("reach", format!("{} from the tip's start (at least {} counts)", mm(self.reach_m), mm(self.min_reach_m))),
            (
                "corrections",
                format!(
                    "{} of {} moving cycles ({:.1} %)",
                    self.corrected_cycles,
                    self.moving_cycles,
                    share(self.corrected_cycles, self.moving_cycles)
                ),
            ),
            ("tracking error", format!("mean {}, max {}", mm(self.tracking_mean_m), mm(self.tracking_max_m))),
            (
                "latency, loss",
                format!(
                    "leader round trip {}, state loss {:.1} %, link lost {} times",
                    self.leader_rtt_ms.map_or("-".into(), |r| format!("{r:.1} ms")),
                    self.leader_state_loss * 100.0,
                    self.leader_link_lost_events
                ),
            ),
            (
                "watchdog",
                format!(
                    "{} stale holds, {} engagements, {} overrun cycles of {}",
                    self.stale_holds, self.engagements, self.cycle_overruns, self.cycles
                ),
            ),
            (
                "unsafe motion",
                if self.unsafe_motion.is_empty() { "none".into() } else { self.unsafe_motion.join("; ") },
            ),
            ("recording", self.follower_recording.clone()),
            ("leader recording", self.leader_recording.clone().unwrap_or_else(|| "-".into())),
            ("trajectory", self.trajectory_png.clone()),
            ("logs", self.logs.clone()),
        ];
        if let Some(c) = &self.new_scan {
            let at = |s: Option<f64>| s.map_or("never".to_owned(), |s| format!("{s:.1} s"));
            rows.push((
                "new scan",
                format!(
                    "{} s into the session; {}: published {}, verified and waiting {}, switched {}, followed on {} after it arrived",
                    c.arrived_s,
                    c.field,
                    at(c.published_s),
                    at(c.waiting_s),
                    at(c.switched_s),
                    at(c.engaged_s)
                ),
            ));
        }
        let mut out = String::new();
        for (name, value) in rows {
            out.push_str(&format!("  {name:<17} {value}\n"));
        }
        out.push_str(&format!("  {:<17} {}\n", "verdict", self.verdict_text()));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_penetration_unsafe_motion_lost_clearance_or_a_session_that_did_nothing_is_not_safe() {
        let audit = SessionAudit {
            min_clearance_m: 0.004,
            cycles: 10,
            moving_cycles: 8,
            engagements: 1,
            reach_m: 0.05,
            ..Default::default()
        };
        let leader = serde_json::json!({"rtt_ms": 101.5, "loss": 0.01, "link_lost_events": 0, "commands_published": 9});
        let follower = serde_json::json!({"cycle_overruns": 1, "recording": "r.mcap"});
        let judged = |audit: &SessionAudit| {
            let mut report = DemoReport::from_parts(audit, &leader, &follower);
            (report.d_safe_m, report.epsilon_m) = (0.005, 0.001);
            report.epsilon_source = "manifest".into();
            report
        };
        let report = judged(&audit);
        assert!(report.safe(), "{:?}", report.failures());
        let table = report.table();
        assert!(table.contains("round trip 101.5 ms") && table.contains("SAFE"), "{table}");
        assert!(table.contains("epsilon 1.00 mm: manifest"), "{table}");
        for (bad, why) in [
            (SessionAudit { penetrating_cycles: 1, ..audit.clone() }, "cycles in tissue"),
            (SessionAudit { min_clearance_m: 0.0039, ..audit.clone() }, "below d_safe"),
            (SessionAudit { engagements: 0, ..audit.clone() }, "never engaged"),
            (SessionAudit { moving_cycles: 0, ..audit.clone() }, "never moved"),
            (SessionAudit { reach_m: 0.019, ..audit.clone() }, "got nowhere"),
            (SessionAudit { min_clearance_m: f64::NAN, ..audit.clone() }, "below d_safe"),
        ] {
            let failures = judged(&bad).failures();
            assert!(failures.iter().any(|f| f.contains(why)), "{why}: {failures:?}");
            assert!(judged(&bad).table().contains("NOT SAFE"));
        }
        // Doing nothing is its own verdict; harm with it stays unsafe.
        let idle = SessionAudit { engagements: 0, ..audit.clone() };
        assert!(matches!(judged(&idle).verdict(), Verdict::DidNothing(_)));
        let both = SessionAudit { engagements: 0, penetrating_cycles: 2, ..audit.clone() };
        assert!(matches!(judged(&both).verdict(), Verdict::Unsafe(why) if why.len() == 2));
        // A new scan whose version the operator never worked on: the session did not
        // do what it was run for.
        let chain = NewScanChain {
            field: "p/airway/v2".into(),
            arrived_s: 10.0,
            published_s: Some(61.5),
            waiting_s: Some(62.0),
            switched_s: Some(62.4),
            engaged_s: None,
        };
        let mut rescanned = judged(&audit);
        rescanned.new_scan = Some(chain.clone());
        assert!(matches!(rescanned.verdict(), Verdict::DidNothing(why) if why[0].contains("never followed on")));
        rescanned.new_scan = Some(NewScanChain { engaged_s: Some(63.9), ..chain });
        assert!(rescanned.safe());
        let table = rescanned.table();
        assert!(
            table.contains(
                "p/airway/v2: published 61.5 s, verified and waiting 62.0 s, switched 62.4 s, followed on 63.9 s"
            ),
            "{table}"
        );
    }
}
