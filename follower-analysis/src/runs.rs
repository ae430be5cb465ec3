//! The closed-loop study of the source method, extended: for every `d_safe`, the same
//! scripted operator runs with no guidance, with the primitive baseline and with the
//! learned field (INF), each measured against the scan's exact distance (S8), plus how
//! much of the air each guidance lets the tool reach. Pure: fields in, runs out; the
//! follower's `study` command writes them. What carries the guided runs is the caller's
//! choice ([`MakeFollower`]): [`kinematic`] is the guidance alone; `telefield study`
//! runs them through the follower's own core on the simulated UR5e.

use std::sync::Arc;

use neural_field::{Bounds, DistanceField, SdfVolume};
use scripted_operator::{Route, ScriptSettings, ScriptedOperator};

use crate::closed_loop::{simulate, Follower, Guidance, Kinematic, RunMetrics, Step};
use guidance::qp::{GuidanceError, GuidanceQp};
use guidance::settings::GuidanceSettings;
use guidance::tool::Tool;
use guidance::vec3;

/// What steers the tool in a run (the names `study.json` uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GuidanceKind {
    /// The QP on the learned (implicit neural) field.
    Inf,
    /// The same, with one row per sample from its own gradient and no ridge probes
    /// (`probe_band_m = 0`): the rows guidance had before it saw every nearby wall, for
    /// comparison.
    InfOneRow,
    /// The QP on the primitive baseline.
    Primitive,
    /// No guidance: the command, speed-limited.
    None,
}

impl GuidanceKind {
    pub const ALL: [GuidanceKind; 4] =
        [GuidanceKind::Inf, GuidanceKind::InfOneRow, GuidanceKind::Primitive, GuidanceKind::None];

    pub fn name(self) -> &'static str {
        match self {
            GuidanceKind::Inf => "inf",
            GuidanceKind::InfOneRow => "inf-one-row",
            GuidanceKind::Primitive => "primitive",
            GuidanceKind::None => "none",
        }
    }
}

/// One run of the study.
#[derive(Debug, Clone)]
pub struct StudyRun {
    pub guidance: GuidanceKind,
    pub d_safe_m: f64,
    pub steps: Vec<Step>,
    pub metrics: RunMetrics,
    /// Share of the region's air where the tool's surface may be with `d_safe` clearance
    /// (by the scan) that the guidance's field also allows (1 for no guidance).
    pub reach: f64,
}

/// The fields a study compares.
pub struct StudyFields<'a> {
    /// The exact distance of the scan, the only judge of clearance.
    pub truth: &'a dyn DistanceField,
    pub learned: Arc<dyn DistanceField>,
    pub primitive: Arc<dyn DistanceField>,
}

/// What carries a guided run: the QP (its settings this run's) and the field it
/// queries in, a follower that starts where the operator's script starts out.
pub type MakeFollower<'m> =
    dyn Fn(GuidanceQp, Arc<dyn DistanceField>, &ScriptedOperator, f64) -> Result<Box<dyn Follower>, StudyError> + 'm;

/// The guidance alone, integrated kinematically ([`Kinematic`]).
pub fn kinematic(
    qp: GuidanceQp,
    field: Arc<dyn DistanceField>,
    operator: &ScriptedOperator,
    rate_hz: f64,
) -> Result<Box<dyn Follower>, StudyError> {
    Ok(Box::new(Kinematic::new(Guidance::Qp { qp: Box::new(qp), field }, operator, rate_hz)))
}

/// What a study runs: one script, one tool, a sweep of `d_safe`.
#[derive(Debug, Clone)]
pub struct StudySpec {
    pub route: Route,
    pub script: ScriptSettings,
    pub tool: Tool,
    /// Guidance settings but for `d_safe`.
    pub base: GuidanceSettings,
    /// The `d_safe` values, metres.
    pub d_safe_m: Vec<f64>,
    pub rate_hz: f64,
}

/// Runs every guidance at every `d_safe`, the guided ones through `follower`, the
/// unguided one kinematically; reach is counted over `reach_points`.
pub fn run_study(
    spec: &StudySpec,
    fields: &StudyFields<'_>,
    reach_points: &[[f64; 3]],
    follower: &MakeFollower<'_>,
) -> Result<Vec<StudyRun>, StudyError> {
    let StudySpec { route, script, tool, base, d_safe_m, rate_hz } = spec;
    let rate_hz = *rate_hz;
    let operator =
        ScriptedOperator::new(route.clone(), script.clone()).map_err(|e| StudyError::Script(e.to_string()))?;
    let mut runs = Vec::new();
    for &d_safe in d_safe_m.iter() {
        let settings = GuidanceSettings { d_safe_m: d_safe, ..*base };
        settings.validate().map_err(|e| StudyError::Guidance(e.into()))?;
        for kind in GuidanceKind::ALL {
            let (steps, metrics, reach) = match kind {
                GuidanceKind::None => {
                    let none = Guidance::None { v_max_m_s: settings.v_max_m_s, w_max_rad_s: settings.w_max_rad_s };
                    let mut none = Kinematic::new(none, &operator, rate_hz);
                    let (steps, metrics) = simulate(&operator, tool, &mut none, fields.truth, d_safe, rate_hz);
                    (steps, metrics, 1.0)
                }
                GuidanceKind::Inf | GuidanceKind::InfOneRow | GuidanceKind::Primitive => {
                    let field = if kind == GuidanceKind::Primitive { &fields.primitive } else { &fields.learned };
                    let settings = match kind {
                        GuidanceKind::InfOneRow => GuidanceSettings { probe_band_m: 0.0, ..settings },
                        // The primitives claim no more air than the scan has: no field error.
                        GuidanceKind::Primitive => GuidanceSettings { field_error_m: 0.0, ..settings },
                        _ => settings,
                    };
                    let qp = GuidanceQp::rigid(tool.clone(), settings).map_err(StudyError::Guidance)?;
                    let mut guided = follower(qp, field.clone(), &operator, rate_hz)?;
                    let (steps, metrics) = simulate(&operator, tool, guided.as_mut(), fields.truth, d_safe, rate_hz);
                    let margin = d_safe + tool.radius_m;
                    (steps, metrics, reach(fields.truth, field.as_ref(), reach_points, margin))
                }
            };
            runs.push(StudyRun { guidance: kind, d_safe_m: d_safe, steps, metrics, reach });
        }
    }
    Ok(runs)
}

/// Why a study could not run.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error("scripted operator: {0}")]
    Script(String),
    #[error(transparent)]
    Guidance(#[from] GuidanceError),
    /// The follower that was to carry a run could not be set up (the arm cannot reach
    /// the route's start, ...).
    #[error("the follower: {0}")]
    Follower(String),
}

/// The voxel centres of `volume` inside `region`: where reach is counted.
pub fn region_voxels(volume: &SdfVolume, region: &Bounds) -> Vec<[f64; 3]> {
    let lo = volume.voxel_index(region.min).map(|v| v.ceil().max(0.0) as usize);
    let hi = volume.voxel_index(region.max).map(|v| v.floor().max(0.0) as usize);
    let mut out = Vec::new();
    for k in lo[2]..=hi[2].min(volume.dims[2] - 1) {
        for j in lo[1]..=hi[1].min(volume.dims[1] - 1) {
            for i in lo[0]..=hi[0].min(volume.dims[0] - 1) {
                out.push(volume.position([i as f64, j as f64, k as f64]));
            }
        }
    }
    out
}

/// The box around the route and its push targets, grown by `pad_m`, within the scan.
pub fn route_region(route: &Route, volume: &SdfVolume, pad_m: f64) -> Bounds {
    let mut min = route.start;
    let mut max = route.start;
    for p in [route.mouth, route.pharynx].iter().chain(&route.push_targets) {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    let bounds = volume.bounds();
    Bounds {
        min: [0, 1, 2].map(|a| (min[a] - pad_m).max(bounds.min[a])),
        max: [0, 1, 2].map(|a| (max[a] + pad_m).min(bounds.max[a])),
    }
}

/// Of the points where the scan leaves at least `margin_m` of air, the share where
/// `field` does too: where the guidance's barrier lets a tool sample settle.
pub fn reach(truth: &dyn DistanceField, field: &dyn DistanceField, points: &[[f64; 3]], margin_m: f64) -> f64 {
    let (mut allowed, mut total) = (0usize, 0usize);
    let mut d_truth = [0.0; 64];
    let mut d_field = [0.0; 64];
    let mut g = [[0.0; 3]; 64];
    for chunk in points.chunks(64) {
        let n = chunk.len();
        if truth.query(chunk, &mut d_truth[..n], &mut g[..n]).is_err()
            || field.query(chunk, &mut d_field[..n], &mut g[..n]).is_err()
        {
            continue;
        }
        for k in 0..n {
            if d_truth[k] >= margin_m {
                total += 1;
                allowed += (d_field[k] >= margin_m) as usize;
            }
        }
    }
    if total == 0 {
        0.0
    } else {
        allowed as f64 / total as f64
    }
}

/// The tool's tip (its sample furthest from the pivot) at each step, patient frame.
pub fn tip_path(tool: &Tool, steps: &[Step]) -> Vec<[f64; 3]> {
    let far = tool.samples.iter().copied().fold([0.0; 3], |a, s| if vec3::norm(s) > vec3::norm(a) { s } else { a });
    steps.iter().map(|s| vec3::add(s.position, vec3::rotate(s.orientation, far))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use guidance::testing::PlaneField;

    #[test]
    fn reach_counts_only_where_the_truth_has_room() {
        let truth = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
        // A field that claims 1 cm less room everywhere.
        let timid = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.01 };
        let points: Vec<[f64; 3]> = (0..100).map(|i| [0.0, 0.0, i as f64 * 0.001]).collect();
        // Truth allows z >= 5.5 mm (94 points); the timid field z >= 15.5 mm (84 of them).
        let share = reach(&truth, &timid, &points, 0.0055);
        assert!((share - 84.0 / 94.0).abs() < 1e-9, "{share}");
        assert_eq!(reach(&truth, &truth, &points, 0.0055), 1.0);
    }
}
