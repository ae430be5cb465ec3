//! The scripted, imperfect operator of the source method's teleoperation experiment:
//! insert the tool through the mouth toward the pharynx, move and rotate freely, push
//! toward tissue repeatedly, retract to the start, all with hand tremor, slow drift
//! and overshoot at the ends of moves. It is a pure function of time and a seed, so
//! the closed-loop study and the leader site's `scripted` device replay exactly the
//! same hand.
//!
//! The route (start, mouth, pharynx, push targets) comes from the caller, who knows the
//! anatomy (the study fits it to the scan); everything is in the `patient` frame,
//! metres and seconds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub type V3 = [f64; 3];

/// Where the hand goes.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// Pivot position at the start and end, outside the mouth.
    pub start: V3,
    /// A point in the oral cavity the tool passes through.
    pub mouth: V3,
    /// The deepest point of the insertion, in the pharynx.
    pub pharynx: V3,
    /// Points the operator pushes toward, each beyond the airway wall.
    pub push_targets: Vec<V3>,
}

/// How the hand moves; defaults follow the source method's experiment in spirit.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptSettings {
    pub seed: u64,
    /// Time to go from the start to the pharynx, seconds.
    pub insert_s: f64,
    /// Time spent moving and rotating freely around the pharynx, seconds.
    pub explore_s: f64,
    /// Amplitude of the free motion around the pharynx point, metres.
    pub explore_amplitude_m: f64,
    /// Largest rotation of the free motion, radians.
    pub explore_rotation_rad: f64,
    /// Time for each push (out and back), seconds.
    pub push_s: f64,
    /// Time to retract to the start, seconds.
    pub retract_s: f64,
    /// Tremor amplitude, metres (physiological tremor: a fraction of a millimetre at 8-12 Hz).
    pub tremor_m: f64,
    /// Drift: standard deviation of the slow wandering of the hand, metres.
    pub drift_m: f64,
    /// Overshoot at the end of each move, as a fraction of the move.
    pub overshoot: f64,
}

impl Default for ScriptSettings {
    fn default() -> Self {
        Self {
            seed: 1,
            insert_s: 6.0,
            explore_s: 8.0,
            explore_amplitude_m: 0.006,
            explore_rotation_rad: 0.25,
            push_s: 2.0,
            retract_s: 5.0,
            tremor_m: 0.0003,
            drift_m: 0.001,
            overshoot: 0.08,
        }
    }
}

/// A commanded pose: pivot position and orientation (unit quaternion `x, y, z, w`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandPose {
    pub position: V3,
    pub orientation: [f64; 4],
}

/// Which part of the script a time falls in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Insert,
    Explore,
    Push(usize),
    Retract,
    Done,
}

/// The scripted operator: its route, its settings and its seeded imperfections.
#[derive(Debug, Clone)]
pub struct ScriptedOperator {
    route: Route,
    settings: ScriptSettings,
    /// Tremor: (frequency Hz, phase) per axis, three components each.
    tremor: [[(f64, f64); 3]; 3],
    /// Drift: low-frequency sinusoids (frequency Hz, phase, weight) per axis.
    drift: [[(f64, f64, f64); 4]; 3],
    /// The orientation the tool is held at: pointing from the start to the mouth.
    base_orientation: [f64; 4],
}

/// Why a script cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScriptError {
    #[error("script setting `{0}` must be finite and not negative (durations positive)")]
    Setting(&'static str),
    #[error("route point `{0}` is not finite")]
    Route(&'static str),
    #[error("the route's start and mouth coincide, so the tool has no direction")]
    NoDirection,
}

impl ScriptedOperator {
    pub fn new(route: Route, settings: ScriptSettings) -> Result<Self, ScriptError> {
        let durations = [
            ("insert_s", settings.insert_s),
            ("explore_s", settings.explore_s),
            ("push_s", settings.push_s),
            ("retract_s", settings.retract_s),
        ];
        for (name, v) in durations {
            if !(v.is_finite() && v > 0.0) {
                return Err(ScriptError::Setting(name));
            }
        }
        let amounts = [
            ("explore_amplitude_m", settings.explore_amplitude_m),
            ("explore_rotation_rad", settings.explore_rotation_rad),
            ("tremor_m", settings.tremor_m),
            ("drift_m", settings.drift_m),
            ("overshoot", settings.overshoot),
        ];
        for (name, v) in amounts {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ScriptError::Setting(name));
            }
        }
        let finite = |p: &V3| p.iter().all(|v| v.is_finite());
        for (name, p) in [("start", &route.start), ("mouth", &route.mouth), ("pharynx", &route.pharynx)] {
            if !finite(p) {
                return Err(ScriptError::Route(name));
            }
        }
        if !route.push_targets.iter().all(finite) {
            return Err(ScriptError::Route("push_targets"));
        }
        let axis = sub(route.mouth, route.start);
        if norm(axis) < 1e-6 {
            return Err(ScriptError::NoDirection);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
        let tremor = std::array::from_fn(|_| {
            std::array::from_fn(|_| (rng.random_range(8.0..12.0), rng.random_range(0.0..std::f64::consts::TAU)))
        });
        let drift = std::array::from_fn(|_| {
            std::array::from_fn(|_| {
                (rng.random_range(0.02..0.3), rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(0.5..1.0))
            })
        });
        // The flange +z (the stick's axis) along the entry direction.
        let base_orientation = rotation_between([0.0, 0.0, 1.0], scale(axis, 1.0 / norm(axis)));
        Ok(Self { route, settings, tremor, drift, base_orientation })
    }

    pub fn route(&self) -> &Route {
        &self.route
    }

    /// Length of the whole script, seconds.
    pub fn duration_s(&self) -> f64 {
        let s = &self.settings;
        s.insert_s + s.explore_s + s.push_s * self.route.push_targets.len() as f64 + s.retract_s
    }

    /// The phase at time `t` (seconds from the start).
    pub fn phase(&self, t: f64) -> Phase {
        let s = &self.settings;
        let mut at = t;
        if at < s.insert_s {
            return Phase::Insert;
        }
        at -= s.insert_s;
        if at < s.explore_s {
            return Phase::Explore;
        }
        at -= s.explore_s;
        let pushes = self.route.push_targets.len();
        if at < s.push_s * pushes as f64 {
            return Phase::Push((at / s.push_s) as usize);
        }
        at -= s.push_s * pushes as f64;
        if at < s.retract_s {
            Phase::Retract
        } else {
            Phase::Done
        }
    }

    /// The hand's commanded pose at time `t`: the scripted path plus overshoot, drift
    /// and tremor. Deterministic in `t` and the seed.
    pub fn pose_at(&self, t: f64) -> HandPose {
        let (ideal, rotation) = self.ideal_at(t);
        let s = &self.settings;
        let mut p = ideal;
        for (a, value) in p.iter_mut().enumerate() {
            let tremor: f64 = self.tremor[a].iter().map(|&(f, ph)| (std::f64::consts::TAU * f * t + ph).sin()).sum();
            let drift: f64 =
                self.drift[a].iter().map(|&(f, ph, w)| w * (std::f64::consts::TAU * f * t + ph).sin()).sum::<f64>();
            *value += s.tremor_m / 3.0 * tremor + s.drift_m / 2.0 * drift;
        }
        HandPose { position: p, orientation: mul(rotation, self.base_orientation) }
    }

    /// The path without tremor and drift, and the extra rotation of the free motion.
    fn ideal_at(&self, t: f64) -> (V3, [f64; 4]) {
        let s = &self.settings;
        let r = &self.route;
        let none = [0.0, 0.0, 0.0, 1.0];
        match self.phase(t) {
            Phase::Insert => {
                // Start -> mouth -> pharynx, timed by distance, with overshoot at the end.
                let u = ease(t / s.insert_s, s.overshoot);
                let first = norm(sub(r.mouth, r.start));
                let second = norm(sub(r.pharynx, r.mouth));
                let along = u * (first + second);
                let p = if along <= first {
                    lerp(r.start, r.mouth, along / first)
                } else {
                    lerp(r.mouth, r.pharynx, (along - first) / second.max(1e-9))
                };
                (p, none)
            }
            Phase::Explore => {
                let tau = t - s.insert_s;
                let w = std::f64::consts::TAU / s.explore_s;
                let a = s.explore_amplitude_m;
                let offset = [a * (w * tau).sin(), a * (2.0 * w * tau).sin() * 0.7, a * (3.0 * w * tau).sin() * 0.5];
                let angle = s.explore_rotation_rad * (w * tau).sin();
                let tilt = from_rotation_vector([angle, 0.6 * angle * (2.0 * w * tau).cos(), 0.0]);
                (add(r.pharynx, offset), tilt)
            }
            Phase::Push(k) => {
                let tau = t - s.insert_s - s.explore_s - k as f64 * s.push_s;
                // Out to the target (beyond the wall) in the first half, back in the second.
                let x = tau / s.push_s;
                let u = if x < 0.5 { ease(2.0 * x, s.overshoot) } else { 1.0 - ease(2.0 * x - 1.0, 0.0) };
                (lerp(r.pharynx, r.push_targets[k], u), none)
            }
            Phase::Retract | Phase::Done => {
                let tau = (t - (self.duration_s() - s.retract_s)).min(s.retract_s);
                let u = ease(tau / s.retract_s, 0.0);
                let first = norm(sub(r.mouth, r.pharynx));
                let second = norm(sub(r.start, r.mouth));
                let along = u * (first + second);
                let p = if along <= first {
                    lerp(r.pharynx, r.mouth, along / first.max(1e-9))
                } else {
                    lerp(r.mouth, r.start, (along - first) / second)
                };
                (p, none)
            }
        }
    }
}

/// Smooth 0 -> 1 (minimum-jerk) that goes past 1 by about `overshoot` late in the move
/// and settles back on 1 at the end, as a hand does when it stops.
fn ease(x: f64, overshoot: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    let smooth = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
    let late = ((x - 0.6) / 0.4).clamp(0.0, 1.0);
    smooth + overshoot * (std::f64::consts::PI * late).sin().powi(2)
}

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn norm(a: V3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn lerp(a: V3, b: V3, t: f64) -> V3 {
    add(a, scale(sub(b, a), t))
}

fn mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn from_rotation_vector(r: V3) -> [f64; 4] {
    let angle = norm(r);
    if angle < 1e-12 {
        return [r[0] / 2.0, r[1] / 2.0, r[2] / 2.0, 1.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [r[0] * s, r[1] * s, r[2] * s, (angle / 2.0).cos()]
}

/// The shortest rotation taking unit vector `from` to unit vector `to`.
fn rotation_between(from: V3, to: V3) -> [f64; 4] {
    let c = from[0] * to[0] + from[1] * to[1] + from[2] * to[2];
    let axis =
        [from[1] * to[2] - from[2] * to[1], from[2] * to[0] - from[0] * to[2], from[0] * to[1] - from[1] * to[0]];
    if c < -1.0 + 1e-12 {
        // Opposite: a half turn about any axis perpendicular to `from`.
        let perp = if from[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
        let a = [
            from[1] * perp[2] - from[2] * perp[1],
            from[2] * perp[0] - from[0] * perp[2],
            from[0] * perp[1] - from[1] * perp[0],
        ];
        let n = norm(a);
        return [a[0] / n, a[1] / n, a[2] / n, 0.0];
    }
    let w = 1.0 + c;
    let n = (w * w + norm(axis).powi(2)).sqrt();
    [axis[0] / n, axis[1] / n, axis[2] / n, w / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn route() -> Route {
        Route {
            start: [0.0, 0.15, 0.0],
            mouth: [0.0, 0.06, -0.04],
            pharynx: [0.0, 0.0, -0.08],
            push_targets: vec![[0.03, 0.0, -0.08], [0.0, -0.03, -0.09], [-0.03, 0.0, -0.08]],
        }
    }

    fn rotate(q: [f64; 4], v: V3) -> V3 {
        let u = [q[0], q[1], q[2]];
        let cross = |a: V3, b: V3| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        let t = scale(cross(u, v), 2.0);
        add(add(v, scale(t, q[3])), cross(u, t))
    }

    #[test]
    fn the_script_goes_in_pushes_out_beyond_the_targets_and_comes_back() {
        let quiet = ScriptSettings { tremor_m: 0.0, drift_m: 0.0, ..Default::default() };
        let op = ScriptedOperator::new(route(), quiet.clone()).unwrap();
        assert!((op.duration_s() - (6.0 + 8.0 + 3.0 * 2.0 + 5.0)).abs() < 1e-12);
        let at = |t: f64| op.pose_at(t).position;
        assert!(norm(sub(at(0.0), route().start)) < 1e-12);
        assert!(norm(sub(at(quiet.insert_s), route().pharynx)) < 1e-9);
        // Mid-push, with overshoot, the hand is at or beyond the target.
        for k in 0..3 {
            let t = quiet.insert_s + quiet.explore_s + (k as f64 + 0.45) * quiet.push_s;
            assert_eq!(op.phase(t), Phase::Push(k));
            let reach = norm(sub(at(t), route().pharynx));
            let target = norm(sub(route().push_targets[k], route().pharynx));
            assert!(reach > target, "push {k}: {reach} of {target}, overshoot carries past the target");
        }
        assert!(norm(sub(at(op.duration_s()), route().start)) < 1e-9);
        assert_eq!(op.phase(op.duration_s() + 1.0), Phase::Done);
    }

    #[test]
    fn the_tool_points_along_the_way_in_and_tremor_is_small_and_seeded() {
        let op = ScriptedOperator::new(route(), ScriptSettings::default()).unwrap();
        let axis = rotate(op.pose_at(0.0).orientation, [0.0, 0.0, 1.0]);
        let entry = sub(route().mouth, route().start);
        let cos = (axis[0] * entry[0] + axis[1] * entry[1] + axis[2] * entry[2]) / norm(entry);
        assert!(cos > 0.999, "{axis:?}");
        let quiet =
            ScriptedOperator::new(route(), ScriptSettings { tremor_m: 0.0, drift_m: 0.0, ..Default::default() })
                .unwrap();
        for i in 0..200 {
            let t = i as f64 * 0.1;
            let shake = norm(sub(op.pose_at(t).position, quiet.pose_at(t).position));
            assert!(shake < 0.003, "t {t}: {shake} m of tremor and drift");
        }
        let again = ScriptedOperator::new(route(), ScriptSettings::default()).unwrap();
        assert_eq!(op.pose_at(3.7), again.pose_at(3.7));
        let other = ScriptedOperator::new(route(), ScriptSettings { seed: 2, ..Default::default() }).unwrap();
        assert_ne!(op.pose_at(3.7), other.pose_at(3.7));
    }

    #[test]
    fn bad_scripts_are_refused() {
        let bad = ScriptSettings { insert_s: 0.0, ..Default::default() };
        assert_eq!(ScriptedOperator::new(route(), bad).unwrap_err(), ScriptError::Setting("insert_s"));
        let mut r = route();
        r.mouth = r.start;
        assert_eq!(ScriptedOperator::new(r, ScriptSettings::default()).unwrap_err(), ScriptError::NoDirection);
        let mut r = route();
        r.pharynx[1] = f64::NAN;
        assert_eq!(ScriptedOperator::new(r, ScriptSettings::default()).unwrap_err(), ScriptError::Route("pharynx"));
    }
}
