//! The closed-loop simulation at the heart of the study: the scripted operator commands
//! a pose at a fixed rate, a [`Follower`] moves the tool one period toward it, and
//! clearance is measured along the whole tool against the ground-truth distance of the
//! scan, never against the model being tested and never only at the QP's samples
//! (DESIGN.md S8, [`guidance::clearance`]).
//!
//! The follower is either [`Kinematic`] (guidance, or nothing, turns the command into a
//! twist that is integrated exactly: the guidance alone) or, in `telefield study`,
//! the follower's own core on the simulated UR5e (the code that drives the arm).
//!
//! Pure: fields, operator and follower in, a trajectory and its metrics out.

use std::sync::Arc;

use neural_field::DistanceField;
use scripted_operator::ScriptedOperator;

use guidance::clearance::{SurfaceClearance, DEFAULT_SPACING_M};
use guidance::qp::{desired_velocity, GuidanceQp, Outcome, SolveMode};
use guidance::tool::Tool;
use guidance::vec3::{self, Quat, V3};

/// What stands between the operator and the tool in the [`Kinematic`] follower.
pub enum Guidance {
    /// Commands go straight to the tool, only speed-limited.
    None { v_max_m_s: f64, w_max_rad_s: f64 },
    /// The QP with the field it queries (a learned model or the primitive baseline).
    Qp { qp: Box<GuidanceQp>, field: Arc<dyn DistanceField> },
}

/// Where the tool is after one period, and how guidance answered in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Followed {
    /// Pivot position and orientation, patient frame.
    pub position: V3,
    pub orientation: Quat,
    /// Whether the follower held (anything but a solution).
    pub held: bool,
    /// Whether guidance answered with the recovery problem (S6).
    pub recovering: bool,
}

/// What moves the tool toward the operator's commanded pivot pose, one control period
/// per call, starting where the operator's script starts.
pub trait Follower {
    fn follow(&mut self, position: V3, orientation: Quat) -> Followed;
}

/// The guidance alone: its twist (or the speed-limited command) integrated exactly over
/// each period, no arm.
pub struct Kinematic {
    guidance: Guidance,
    position: V3,
    orientation: Quat,
    dt_s: f64,
}

impl Kinematic {
    /// Starting at the operator's start pose, at `rate_hz`.
    pub fn new(guidance: Guidance, operator: &ScriptedOperator, rate_hz: f64) -> Self {
        let start = operator.pose_at(0.0);
        Self { guidance, position: start.position, orientation: start.orientation, dt_s: 1.0 / rate_hz }
    }
}

impl Follower for Kinematic {
    fn follow(&mut self, position: V3, orientation: Quat) -> Followed {
        let (p, q, dt) = (self.position, self.orientation, self.dt_s);
        let (v_des, w_des) = desired_velocity(p, q, position, orientation, dt);
        let (v, w, held, recovering) = match &mut self.guidance {
            Guidance::None { v_max_m_s, w_max_rad_s } => {
                (clip(v_des, *v_max_m_s), clip(w_des, *w_max_rad_s), false, false)
            }
            Guidance::Qp { qp, field } => match qp.solve(field.as_ref(), p, q, v_des, w_des) {
                Outcome::Solved(sol) => (sol.v, sol.w, false, sol.mode == SolveMode::Recovery),
                _ => ([0.0; 3], [0.0; 3], true, false),
            },
        };
        self.position = vec3::add(p, vec3::scale(v, dt));
        self.orientation = normalise(vec3::mul(vec3::from_rotation_vector(vec3::scale(w, dt)), q));
        Followed { position: self.position, orientation: self.orientation, held, recovering }
    }
}

/// One control step of the simulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub t_s: f64,
    /// Pivot position and orientation after the step, patient frame.
    pub position: V3,
    pub orientation: Quat,
    /// Smallest ground-truth clearance of the tool's whole surface (distance minus
    /// radius), metres.
    pub clearance_m: f64,
    /// Distance from the pivot to the commanded position, metres.
    pub tracking_error_m: f64,
    /// Whether the commanded pose itself kept the tool at least `d_safe` from tissue.
    pub command_safe: bool,
    /// Whether guidance held (anything but a solution).
    pub held: bool,
    /// Whether guidance answered with the recovery problem (S6).
    pub recovering: bool,
}

/// Metrics of one run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunMetrics {
    /// Episodes in which the tool's surface entered tissue (clearance below zero).
    pub penetrations: u32,
    /// Deepest penetration, metres (0 when none).
    pub max_depth_m: f64,
    pub min_clearance_m: f64,
    /// Mean and largest tracking error over the steps whose command was safe, metres.
    pub tracking_mean_m: f64,
    pub tracking_max_m: f64,
    pub held_steps: u64,
    /// Steps answered by the recovery problem.
    pub recovery_steps: u64,
    pub steps: u64,
    /// How far into the airway the tool got against the commanded route: the pivot's
    /// deepest advance along the route (start to pharynx) over the route's own, so 1
    /// is the commanded depth.
    pub route_reach: f64,
    /// The most the clearance ever fell below `min(d_safe, best clearance so far)`,
    /// metres (0 when never): S8 for a run that may start inside the margin, where the
    /// tool may only move away.
    pub margin_shortfall_m: f64,
}

/// Runs the operator's whole script at `rate_hz` through `follower` and measures it
/// against `truth`.
pub fn simulate(
    operator: &ScriptedOperator,
    tool: &Tool,
    follower: &mut dyn Follower,
    truth: &dyn DistanceField,
    d_safe_m: f64,
    rate_hz: f64,
) -> (Vec<Step>, RunMetrics) {
    let dt = 1.0 / rate_hz;
    let steps = (operator.duration_s() * rate_hz).ceil() as usize;
    let start = operator.pose_at(0.0);
    let mut surface = SurfaceClearance::new(tool, DEFAULT_SPACING_M);
    let mut clearance = |p: V3, q: Quat| surface.measure(truth, p, q);
    let mut out = Vec::with_capacity(steps);
    for s in 1..=steps {
        let t = s as f64 * dt;
        let cmd = operator.pose_at(t);
        let Followed { position: p, orientation: q, held, recovering } = follower.follow(cmd.position, cmd.orientation);
        let command_safe = clearance(cmd.position, cmd.orientation) >= d_safe_m;
        let clearance_m = clearance(p, q);
        out.push(Step {
            t_s: t,
            position: p,
            orientation: q,
            clearance_m,
            tracking_error_m: vec3::norm(vec3::sub(cmd.position, p)),
            command_safe,
            held,
            recovering,
        });
    }
    let mut metrics = measure(&out);
    let route = operator.route();
    let along = vec3::sub(route.pharynx, start.position);
    let depth = vec3::norm(along).max(1e-9);
    let advance = |p: V3| vec3::dot(vec3::sub(p, start.position), along) / (depth * depth);
    metrics.route_reach = out.iter().map(|s| advance(s.position)).fold(0.0, f64::max);
    let mut best = clearance(start.position, start.orientation);
    for s in &out {
        metrics.margin_shortfall_m = metrics.margin_shortfall_m.max(best.min(d_safe_m) - s.clearance_m);
        best = best.max(s.clearance_m);
    }
    (out, metrics)
}

/// Metrics of a trajectory.
pub fn measure(steps: &[Step]) -> RunMetrics {
    let mut m = RunMetrics { min_clearance_m: f64::INFINITY, steps: steps.len() as u64, ..Default::default() };
    let mut inside = false;
    let (mut sum, mut count) = (0.0, 0u64);
    for s in steps {
        if s.clearance_m < 0.0 {
            if !inside {
                m.penetrations += 1;
            }
            inside = true;
            m.max_depth_m = m.max_depth_m.max(-s.clearance_m);
        } else {
            inside = false;
        }
        m.min_clearance_m = m.min_clearance_m.min(s.clearance_m);
        if s.command_safe {
            sum += s.tracking_error_m;
            count += 1;
            m.tracking_max_m = m.tracking_max_m.max(s.tracking_error_m);
        }
        m.held_steps += s.held as u64;
        m.recovery_steps += s.recovering as u64;
    }
    m.tracking_mean_m = if count > 0 { sum / count as f64 } else { 0.0 };
    m
}

fn clip(v: V3, max: f64) -> V3 {
    let n = vec3::norm(v);
    if n > max {
        vec3::scale(v, max / n)
    } else {
        v
    }
}

fn normalise(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

#[cfg(test)]
mod tests {
    use super::*;
    use guidance::testing::PlaneField;
    use guidance::GuidanceSettings;
    use scripted_operator::{Route, ScriptSettings};

    /// Tissue below z = 0; the operator starts above and pushes through it.
    fn setup() -> (ScriptedOperator, Tool, PlaneField) {
        let route = Route {
            start: [0.0, 0.0, 0.20],
            mouth: [0.0, 0.0, 0.16],
            pharynx: [0.0, 0.0, 0.13],
            push_targets: vec![[0.0, 0.0, 0.08], [0.01, 0.0, 0.085]],
        };
        let settings = ScriptSettings { explore_s: 2.0, ..Default::default() };
        let operator = ScriptedOperator::new(route, settings).unwrap();
        (operator, Tool::stick(0.1, 0.002, 8).unwrap(), PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 })
    }

    #[test]
    fn unguided_the_script_drives_the_tool_into_tissue_and_guided_it_keeps_d_safe() {
        let (operator, tool, floor) = setup();
        let settings = GuidanceSettings { d_safe_m: 0.005, time_limit_s: 1.0, ..Default::default() };
        let none = Guidance::None { v_max_m_s: settings.v_max_m_s, w_max_rad_s: settings.w_max_rad_s };
        let (_, none) =
            simulate(&operator, &tool, &mut Kinematic::new(none, &operator, 500.0), &floor, settings.d_safe_m, 500.0);
        assert!(none.penetrations >= 2, "{none:?}");
        assert!(none.max_depth_m > 0.01, "{none:?}");
        let qp = Box::new(GuidanceQp::rigid(tool.clone(), settings).unwrap());
        let guided = Guidance::Qp { qp, field: Arc::new(floor) };
        let mut follower = Kinematic::new(guided, &operator, 500.0);
        let (steps, guided) = simulate(&operator, &tool, &mut follower, &floor, settings.d_safe_m, 500.0);
        assert_eq!(guided.penetrations, 0, "{guided:?}");
        // Exact field, linear constraint: clearance stays at d_safe within a fraction of a millimetre.
        assert!(guided.min_clearance_m > settings.d_safe_m - 2e-4, "{guided:?}");
        assert_eq!(guided.held_steps, 0);
        assert_eq!(steps.len() as u64, guided.steps);
        // Where the command is safe, guidance follows it closely.
        assert!(guided.tracking_mean_m < 0.005, "{guided:?}");
    }
}
