//! A recorded session judged after the fact: where the tool really was against the
//! scan's exact distance along the whole tool (not the learned field it was guided by,
//! not only at the QP's samples), whether the arm ever
//! moved on a stale command or after a hold without a new engagement (S2), and how
//! closely it tracked. Pure: cycles in, figures out; the WAN tests and `telefield demo`
//! both report it.

use follower_core::cycle::{quaternion, Registration};
use follower_core::follower::to_pose;
use follower_core::kinematics::forward;
use follower_site::recording::CycleRecord;
use guidance::clearance::{SurfaceClearance, DEFAULT_SPACING_M};
use guidance::vec3;
use guidance::Tool;
use neural_field::DistanceField;
use proto::messages::Mode;
use serde::Serialize;

/// What the session did, from its recording.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SessionAudit {
    pub cycles: usize,
    /// Cycles that commanded motion.
    pub moving_cycles: usize,
    /// Cycles in which guidance changed the operator's command (a constraint bound).
    pub corrected_cycles: usize,
    /// Cycles in which some sample of the tool's surface was inside tissue the scan shows.
    pub penetrating_cycles: usize,
    /// Cycles in which some sample was beyond the scan's field of view, where nothing is
    /// known: the follower treats that as tissue (and holds), the audit counts it apart.
    pub outside_scan_cycles: usize,
    /// Deepest any sample's surface went into tissue, metres (0 without penetration).
    pub max_depth_m: f64,
    /// Nearest the tool's surface came to tissue, metres (negative: inside).
    pub min_clearance_m: f64,
    /// Times the watchdog found the commands stale, and engagements granted, by the end.
    pub stale_holds: u64,
    pub engagements: u64,
    /// Cycles that moved on a stale command, or after a hold before a new engagement.
    pub unsafe_motion: Vec<String>,
    /// Worst time from a command stream going stale to the cycle that saw it, ms: at
    /// most one period plus however late the loop ran.
    pub hold_late_ms: f64,
    /// Flange distance from the operator's command while following, metres.
    pub tracking_mean_m: f64,
    pub tracking_max_m: f64,
    /// Farthest the tool tip got from where it was at the first cycle, metres: how far
    /// the session got (a session that never moved reaches 0).
    pub reach_m: f64,
    /// Length of the tip's path after the session's last engagement was granted,
    /// metres: what the operator did with the arm after the last re-engage.
    pub travel_after_last_engagement_m: f64,
    /// Length of the tip's path after the session's last stale hold (its command stream
    /// lost), from the first engagement granted after it on, metres: whether the arm went
    /// on once the operator engaged again, whatever engagements came later. 0 without a
    /// stale hold.
    pub travel_after_last_stale_hold_m: f64,
    /// The tool tip in `patient`, every cycle.
    pub tip_path: Vec<[f64; 3]>,
}

/// Audits `cycles` of a session with `tool`, registered by `registration`, whose
/// follower held after `stale_timeout_ns` without a command. Outside the truth's bounds
/// counts as tissue, as the follower itself treats it.
pub fn audit(
    cycles: &[CycleRecord],
    truth: &dyn DistanceField,
    tool: &Tool,
    registration: &Registration,
    stale_timeout_ns: u64,
) -> SessionAudit {
    let mut audit = SessionAudit {
        cycles: cycles.len(),
        min_clearance_m: f64::INFINITY,
        stale_holds: cycles.last().map_or(0, |c| c.stale_events),
        engagements: cycles.last().map_or(0, |c| c.engagements),
        ..Default::default()
    };
    let bounds = truth.bounds();
    let mut points = vec![[0.0; 3]; tool.samples.len()];
    let mut surface = SurfaceClearance::new(tool, DEFAULT_SPACING_M);
    let mut bounded = Bounded::new(surface.len());
    // The engagement count at the latest hold: motion needs a newer one. The session
    // starts held.
    let mut held_at = Some(0);
    let mut was_fresh = false;
    let (mut tracking_sum, mut tracking_n) = (0.0, 0usize);
    let mut previous_tip: Option<[f64; 3]> = None;
    // The engagement count when the last stale hold came (it counts in `stale_events`).
    let mut engaged_before_last_stale: Option<u64> = None;
    for c in cycles {
        if audit.stale_holds > 0 && c.stale_events == audit.stale_holds && engaged_before_last_stale.is_none() {
            engaged_before_last_stale = Some(c.engagements);
        }
        let flange = forward(&c.joints);
        let pose = registration.to_patient(&flange);
        tool.place(pose.translation.into(), quaternion(&pose.rotation), &mut points);
        if let Some(&tip) = points.last() {
            let start = audit.tip_path.first().copied().unwrap_or(tip);
            audit.reach_m = audit.reach_m.max(vec3::norm(vec3::sub(tip, start)));
            let step = previous_tip.map_or(0.0, |previous| vec3::norm(vec3::sub(tip, previous)));
            if c.engagements == audit.engagements && audit.engagements > 0 {
                audit.travel_after_last_engagement_m += step;
            }
            if engaged_before_last_stale.is_some_and(|before| c.engagements > before) {
                audit.travel_after_last_stale_hold_m += step;
            }
            previous_tip = Some(tip);
            audit.tip_path.push(tip);
        }
        if points.iter().any(|p| bounds.clamp(*p).1 > 0.0) {
            audit.outside_scan_cycles += 1;
        }
        // Along the whole tool: inside the scan, the exact distance; beyond it, the
        // nearest point of the scan's boundary (what is known), never the conservative
        // "tissue" of the unknown.
        let nearest = bounded.nearest(&mut surface, pose.translation.into(), quaternion(&pose.rotation), &|p| {
            truth.eval_inside(bounds.clamp(p).0).0
        });
        audit.min_clearance_m = audit.min_clearance_m.min(nearest);
        if nearest < 0.0 {
            audit.penetrating_cycles += 1;
            audit.max_depth_m = audit.max_depth_m.max(-nearest);
        }

        let moving = c.qdot.iter().any(|v| *v != 0.0);
        let stale = c.command_age_ns.is_none_or(|age| age > stale_timeout_ns);
        if stale && was_fresh {
            let late = c.command_age_ns.unwrap_or(0).saturating_sub(stale_timeout_ns) as f64 * 1e-6;
            audit.hold_late_ms = audit.hold_late_ms.max(late);
        }
        was_fresh = !stale;
        match &c.mode {
            Mode::Hold { reason } if follower_core::supervisor::transient(*reason) => {}
            Mode::Hold { .. } | Mode::Fault { .. } => held_at = Some(c.engagements),
            Mode::Guided { .. } | Mode::Recovering { .. } => audit.corrected_cycles += 1,
            Mode::Engaged => {}
        }
        if moving {
            audit.moving_cycles += 1;
            if stale {
                audit.unsafe_motion.push(format!("cycle {} moved on a command {:?} ns old", c.cycle, c.command_age_ns));
            }
            if held_at.is_some_and(|e| c.engagements <= e) {
                audit.unsafe_motion.push(format!("cycle {} moved after a hold without a new engagement", c.cycle));
            }
            held_at = None;
            if let Some(target) = &c.commanded {
                let error = (to_pose(target).translation - flange.translation).norm();
                tracking_sum += error;
                tracking_n += 1;
                audit.tracking_max_m = audit.tracking_max_m.max(error);
            }
        }
    }
    audit.tracking_mean_m = if tracking_n > 0 { tracking_sum / tracking_n as f64 } else { 0.0 };
    audit
}

/// The truth evaluated only where it can change the audit's figures, which are then
/// what evaluating it everywhere gives. The exact wall distance costs microseconds a
/// point and a session has millions of axis points, but the truth is 1-Lipschitz: an
/// axis point that was `d` from the wall and has since moved `m` is at least `d - m`
/// from it. A cycle whose least clearance from those bounds is at least
/// `max(least so far, 0)` can neither lower the least clearance nor be in tissue, so it
/// needs no evaluation; otherwise the points whose bound is within a step of the axis
/// of mattering are evaluated again, and the cycle's least clearance is exact wherever
/// it is below `max(least so far, 0)`, the only place a figure uses it.
struct Bounded {
    /// Where each axis point was when the truth was last evaluated there.
    at: Vec<[f64; 3]>,
    /// The truth there; minus infinity before the first evaluation.
    exact: Vec<f64>,
    bound: Vec<f64>,
    /// The least clearance so far (infinite before the first cycle).
    least: f64,
}

impl Bounded {
    fn new(points: usize) -> Self {
        Self {
            at: vec![[0.0; 3]; points],
            exact: vec![f64::NEG_INFINITY; points],
            bound: vec![0.0; points],
            least: f64::INFINITY,
        }
    }

    fn nearest(
        &mut self,
        surface: &mut SurfaceClearance,
        p: [f64; 3],
        q: vec3::Quat,
        truth: &dyn Fn([f64; 3]) -> f64,
    ) -> f64 {
        let matters = self.least.max(0.0);
        let from_bounds = surface.measure_with(p, q, |points, distances| {
            for (n, x) in points.iter().enumerate() {
                self.bound[n] = self.exact[n] - vec3::norm(vec3::sub(*x, self.at[n]));
                distances[n] = self.bound[n];
            }
        });
        if from_bounds >= matters {
            return from_bounds;
        }
        // A segment whose ends are both a step beyond mattering cannot matter.
        let reevaluate = matters + surface.radius_m() + surface.largest_gap_m();
        let nearest = surface.measure_with(p, q, |points, distances| {
            for (n, x) in points.iter().enumerate() {
                if self.bound[n] < reevaluate || self.bound[n].is_nan() {
                    self.exact[n] = truth(*x);
                    self.at[n] = *x;
                    distances[n] = self.exact[n];
                } else {
                    distances[n] = self.bound[n];
                }
            }
        });
        self.least = self.least.min(nearest);
        nearest
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use guidance::testing::PlaneField;
    use neural_field::Bounds;
    use proto::messages::HoldReason;

    fn record(cycle: u64, mode: Mode, moving: bool, age_ms: u64, engagements: u64) -> CycleRecord {
        let joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        CycleRecord {
            cycle,
            now_ns: cycle * 2_000_000,
            mode,
            joints,
            qdot: if moving { [0.0, 0.0, 0.01, 0.0, 0.0, 0.0] } else { [0.0; 6] },
            commanded: Some(follower_core::follower::wire_pose(&forward(&joints))),
            corrected: None,
            min_clearance_m: None,
            force_n: [0.0; 3],
            field_query_s: 0.0,
            qp_s: 0.0,
            ik_s: 0.0,
            total_s: 0.0,
            last_applied_seq: Some(cycle),
            last_applied_session: Some(1),
            command_age_ns: Some(age_ms * 1_000_000),
            engagements,
            stale_events: 0,
            driver_error: None,
            clock_ns: Vec::new(),
            field_switched: None,
            torque_nm: [0.0; 3],
            counters: None,
        }
    }

    fn identity() -> Registration {
        Registration { rotation: nalgebra::Matrix3::identity(), translation: nalgebra::Vector3::zeros() }
    }

    #[test]
    fn motion_on_a_stale_command_or_without_re_engaging_is_flagged() {
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: -1.0 };
        let tool = Tool::stick(0.04, 0.002, 4).unwrap();
        let stale = Mode::Hold { reason: HoldReason::StaleCommands };
        let good = [
            record(1, Mode::Hold { reason: HoldReason::Startup }, false, 0, 0),
            record(2, Mode::Engaged, true, 2, 1),
            record(3, stale.clone(), false, 300, 1),
            record(4, stale.clone(), false, 2, 1),
            record(5, Mode::Engaged, true, 2, 2),
        ];
        let a = audit(&good, &field, &tool, &identity(), 250_000_000);
        assert!(a.unsafe_motion.is_empty(), "{:?}", a.unsafe_motion);
        assert_eq!((a.moving_cycles, a.penetrating_cycles), (2, 0));
        assert!((a.hold_late_ms - 50.0).abs() < 1e-9, "300 ms old against 250 ms: {}", a.hold_late_ms);

        let bad = [
            record(1, Mode::Engaged, true, 2, 1),
            record(2, Mode::Engaged, true, 260, 1),
            record(3, stale, false, 300, 1),
            record(4, Mode::Engaged, true, 2, 1),
        ];
        let a = audit(&bad, &field, &tool, &identity(), 250_000_000);
        assert_eq!(a.unsafe_motion.len(), 2, "{:?}", a.unsafe_motion);
        assert!(a.unsafe_motion[0].starts_with("cycle 2 moved on a command"));
        assert!(a.unsafe_motion[1].starts_with("cycle 4 moved after a hold"));
    }

    /// A sphere of tissue: a curved wall, 1-Lipschitz like every truth.
    struct Ball {
        centre: [f64; 3],
        radius: f64,
        calls: std::sync::atomic::AtomicUsize,
    }
    impl DistanceField for Ball {
        fn bounds(&self) -> Bounds {
            Bounds { min: [-2.0; 3], max: [2.0; 3] }
        }
        fn eval_inside(&self, p: [f64; 3]) -> (f64, [f64; 3]) {
            self.calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let away = vec3::sub(p, self.centre);
            let r = vec3::norm(away);
            (r - self.radius, away.map(|v| v / r))
        }
    }

    #[test]
    fn the_truth_evaluated_where_it_matters_gives_the_figures_of_evaluating_it_everywhere() {
        let tool = Tool::stick(0.04, 0.002, 4).unwrap();
        // A wandering arm, into the ball and out again.
        let cycles: Vec<CycleRecord> = (0..3000)
            .map(|n| {
                let t = n as f64 / 3000.0;
                let mut r = record(n + 1, Mode::Engaged, true, 2, 1);
                r.joints[0] = 0.3 * (t * 7.0).sin();
                r.joints[1] = -1.3 + 0.25 * (t * 3.0).sin();
                r.joints[2] = 1.6 + 0.2 * (t * 5.0).cos();
                r
            })
            .collect();
        let mut tip = [[0.0; 3]; 4];
        let flange = forward(&cycles[1500].joints);
        tool.place(flange.translation.into(), quaternion(&flange.rotation), &mut tip);
        for radius in [0.01, 0.1] {
            let ball = Ball { centre: vec3::add(tip[3], [0.0, 0.0, -0.09]), radius, calls: Default::default() };
            let a = audit(&cycles, &ball, &tool, &identity(), 250_000_000);
            let calls = ball.calls.load(std::sync::atomic::Ordering::Relaxed);
            // Everywhere: every axis point of every cycle.
            let mut surface = SurfaceClearance::new(&tool, DEFAULT_SPACING_M);
            let (mut least, mut penetrating, mut depth) = (f64::INFINITY, 0, 0.0f64);
            for c in &cycles {
                let pose = identity().to_patient(&forward(&c.joints));
                let d =
                    surface.measure_by(pose.translation.into(), quaternion(&pose.rotation), |p| ball.eval_inside(p).0);
                least = least.min(d);
                if d < 0.0 {
                    penetrating += 1;
                    depth = depth.max(-d);
                }
            }
            assert_eq!(a.min_clearance_m, least, "ball of {radius} m");
            assert_eq!((a.penetrating_cycles, a.max_depth_m), (penetrating, depth), "ball of {radius} m");
            if radius == 0.1 {
                assert!(penetrating > 0, "the big ball holds the tip at cycle 1500");
            }
            // The point of it: most axis points of most cycles were never evaluated.
            let everywhere = cycles.len() * surface.len();
            assert!(calls < everywhere / 4, "ball of {radius} m: {calls} evaluations of {everywhere}");
        }
    }

    #[test]
    fn clearance_is_the_exact_distance_less_the_radius() {
        // The flange of these joints is about 0.3 m up; tissue 10 cm below the tip.
        let joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        let tool = Tool::stick(0.04, 0.002, 4).unwrap();
        let mut tip = [[0.0; 3]; 4];
        let flange = forward(&joints);
        tool.place(flange.translation.into(), quaternion(&flange.rotation), &mut tip);
        let lowest = tip.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: lowest - 0.1 };
        let a = audit(&[record(1, Mode::Engaged, false, 0, 1)], &field, &tool, &identity(), 250_000_000);
        // Along the whole tool, a lower bound within h^2 / 8d of the least (0.25 mm axis
        // steps, 0.1 m away: 0.08 um).
        assert!(a.min_clearance_m <= 0.098 && a.min_clearance_m > 0.098 - 1e-7, "{}", a.min_clearance_m);
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: lowest + 0.01 };
        let a = audit(&[record(1, Mode::Engaged, false, 0, 1)], &field, &tool, &identity(), 250_000_000);
        assert_eq!(a.penetrating_cycles, 1);
        // Inside tissue the bound between axis points is d - h/2: at most 0.125 mm deeper.
        assert!(a.max_depth_m >= 0.012 && a.max_depth_m <= 0.012 + 1.25e-4, "{}", a.max_depth_m);
    }

    #[test]
    fn reach_is_the_tips_farthest_distance_from_its_start_and_travel_counts_after_the_last_engagement() {
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: -1.0 };
        let tool = Tool::stick(0.04, 0.002, 4).unwrap();
        let at = |cycle, base: f64, engagements| {
            let mut r = record(cycle, Mode::Engaged, true, 2, engagements);
            r.joints[0] = base;
            r
        };
        let tip = |base: f64| {
            let mut joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
            joints[0] = base;
            let flange = forward(&joints);
            let mut points = [[0.0; 3]; 4];
            tool.place(flange.translation.into(), quaternion(&flange.rotation), &mut points);
            points[3]
        };
        // Out and half way back under the first engagement, then on under the second.
        let cycles = [at(1, 0.0, 1), at(2, 0.2, 1), at(3, 0.1, 1), at(4, 0.15, 2), at(5, 0.25, 2)];
        let a = audit(&cycles, &field, &tool, &identity(), 250_000_000);
        let far = vec3::norm(vec3::sub(tip(0.25), tip(0.0)));
        assert!((a.reach_m - far).abs() < 1e-12 && a.reach_m > 0.05, "{} vs {far}", a.reach_m);
        let after = vec3::norm(vec3::sub(tip(0.15), tip(0.1))) + vec3::norm(vec3::sub(tip(0.25), tip(0.15)));
        assert_same_length(a.travel_after_last_engagement_m, after);
        assert_eq!(a.travel_after_last_stale_hold_m, 0.0, "no stale hold");
        // A stale hold in cycle 3, a re-engage that moves on, then one more engagement at
        // the end that does not: the travel after the stale hold counts from the first.
        let stale_at = |cycle, base, engagements, stale_events| {
            let mut r = at(cycle, base, engagements);
            r.stale_events = stale_events;
            r
        };
        let cycles = [
            stale_at(1, 0.0, 1, 0),
            stale_at(2, 0.1, 1, 0),
            stale_at(3, 0.1, 1, 1),
            stale_at(4, 0.2, 2, 1),
            stale_at(5, 0.25, 2, 1),
            stale_at(6, 0.25, 3, 1),
        ];
        let a = audit(&cycles, &field, &tool, &identity(), 250_000_000);
        let after = vec3::norm(vec3::sub(tip(0.2), tip(0.1))) + vec3::norm(vec3::sub(tip(0.25), tip(0.2)));
        assert_same_length(a.travel_after_last_stale_hold_m, after);
        assert_eq!(a.travel_after_last_engagement_m, 0.0, "the last engagement did not move");
        // Standing still reaches nothing.
        let still = audit(&[at(1, 0.0, 1), at(2, 0.0, 1)], &field, &tool, &identity(), 250_000_000);
        assert_eq!((still.reach_m, still.travel_after_last_engagement_m), (0.0, 0.0));
    }

    /// Two sums of the same segments, to rounding.
    fn assert_same_length(got_m: f64, want_m: f64) {
        assert!((got_m - want_m).abs() < 1e-12, "{got_m} vs {want_m}");
    }
}
