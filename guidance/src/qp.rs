//! The safety QP of DESIGN.md, built once per tool and updated in place every cycle.
//!
//! Variables `x = [v; w]` (pivot velocity, angular velocity), or `x = v` for the point
//! model. Clarabel solves `min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K` with
//! - `P = 2 diag((1 + lambda) I, (mu + lambda) I)`, `q = -2 [v_des; mu w_des]`
//!   (the DESIGN.md cost up to a constant);
//! - one nonnegative row per wall a sample sees: `-n . v - (r_k x n) . w <= eta (d - margin)`
//!   with `r_k = x_k - p` (the velocity of sample `k` is `v + w x r_k`, and
//!   `(w x r) . g = w . (r x g)`), `n` the wall's unit normal and `d` its distance;
//! - second-order cones `|v| <= v_max`, `|w| <= w_max` and `|v + w x r_tip| <= v_max`:
//!   the speed of a point of a segment is largest at one of its ends, so the pivot's
//!   and the tip's balls hold every point of a stick within `v_max` (S7).
//!
//! What the rows stand for (S8, the whole tool):
//! - **Unit normals.** A distance field's gradient has length 1 wherever one wall is
//!   nearest; a learned field's is shorter near every ridge, which would weaken the row.
//!   Rows use the normalised gradient.
//! - **Every nearby wall.** One gradient describes one wall. Where two walls meet (a
//!   ridge of the distance, `d = min(d_A, d_B)`), a row for A alone lets the sample slide
//!   into B, which gets its row only once it is nearest, a cycle late; over a slide the
//!   loss is about (speed across the ridge) / eta. So every sample within
//!   [`GuidanceSettings::probe_band_m`] of its margin looks around its probe site, the
//!   point of a lattice half a probe radius apart nearest to it (so at most 0.43 probe
//!   radii away): the field at the site and at [`PROBES_PER_SAMPLE`] probes `y` around
//!   it, four at [`GuidanceSettings::probe_radius_m`] across the site's normal and one
//!   along it past the middle between this wall and any facing wall near enough to bind
//!   (a slit's, a tube's other side); a band of 0 turns probing off. Each of these
//!   points sees a wall: its tissue point `y - d_y n_y` and unit normal `n_y`. Each wall
//!   the sample's own row does not describe (its normal more than about 5 degrees from
//!   the sample's) adds the row of the plane through that tissue point at `x_k`, at
//!   distance `n_y . (x_k - (y - d_y n_y))`: for the exact distance a lower bound of the
//!   distance from `x_k` to that tissue point, exact for flat walls. Look-ahead at the
//!   predicted points needs the step first and a Lipschitz bound (`|u_k| <= eta (d_k -
//!   margin)`) stops all sliding at the margin, so neither was chosen.
//! - **Probing once per site.** What a site sees is a function of the site and the
//!   field alone, so the walls are remembered while a sample stays nearest to the same
//!   site (the tool moves at most `v_max` per second, a tenth of a millimetre per cycle
//!   at 500 Hz, so a sample keeps its site for several cycles) and forgotten when the
//!   field (its address) or the margin changes. The answer does not depend on what was
//!   remembered, only the cost does (a test compares both bit for bit); the bench
//!   measures both.
//! - **Between samples.** The tool is a capsule around the polyline of its samples. For
//!   the exact distance, a point between two samples `h` apart that both keep `D` from
//!   every tissue point keeps at least `sqrt(D^2 - h^2/4)` (expand `|t - x|^2` along the
//!   segment), so each sample's margin is `R + sqrt(R_low^2 + h^2/4) - R_low` with
//!   `R = d_safe + radius` and `R_low = R - field_error` (the field's certified error,
//!   [`GuidanceSettings::field_error_m`]): the surface between samples then keeps `R`
//!   up to the same error.
//! - **Rows that cannot bind are left out.** Every point of the tool moves at most
//!   `v_max` (the speed cones below), so a unit-normal row `-n . u_k <= b` with
//!   `b > v_max` holds for every velocity the cones admit: it changes neither the
//!   feasible set nor the answer (nor the recovery problem, which only raises negative
//!   right-hand sides), only the solver's work. With the defaults (`v_max / eta` = 1 cm)
//!   a sample more than a centimetre beyond its margin writes no row. A small slack
//!   ([`NEVER_BINDING_SLACK`]) covers the solver's tolerance on the cones; the returned
//!   twist is checked against the speed limits, which imply every row left out.
//!
//! Each cycle fills the constraint rows once and solves with the dense interior-point
//! method of [`crate::dense_ipm`] (about ten times faster than clarabel on this shape);
//! when that does not converge, and always under [`Method::Clarabel`], clarabel solves
//! the same problem, sized for the most rows a cycle can have (unused rows are `0 <= 1`).
//! Its sparsity pattern never changes, so each cycle only overwrites the values of `A`,
//! `b` and `q` (clarabel's data-updating API; presolve and equilibration are off so the
//! updates are allowed and exact).
//!
//! When the constraints cannot all hold (a sample is already inside its margin and
//! cannot retreat fast enough within the speed limits, or two walls pinch the tool), the
//! step solves the recovery problem of DESIGN.md S6: every row's right-hand side is
//! raised to at least 0, so samples inside the margin may not approach any wall further
//! while the others keep their barrier and the speed limits stay. Zero velocity is
//! always feasible there, so the operator can always steer out; the solution says
//! [`SolveMode::Recovery`], and the next cycle tries the normal problem first. A row that
//! asks its sample to move away faster than the speed limits let any point of the tool
//! move proves the normal problem infeasible without a solver; where it is barely so,
//! neither solver found a certificate within its cap, and the arm held. A field
//! error, a non-finite distance, gradient or solution, a solver failure and the time
//! limit are holds, each with its own outcome. A solution the solver calls solved is
//! checked against every row and speed limit again, NaN-safely, before it is returned.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use neural_field::{DistanceField, QueryError};

use crate::dense_ipm::{DenseIpm, DenseOutcome, DenseProblem};
use crate::settings::{GuidanceSettings, SettingsError};
use crate::tool::Tool;
use crate::vec3::{self, Quat, V3};

/// How far a returned velocity may violate a constraint, m/s (solver tolerance).
pub const CONSTRAINT_TOLERANCE: f64 = 1e-6;

/// Ridge probes per sample: both ways along two directions across its normal, and one
/// along it, away from the wall (where a slit's far wall or a tube's opposite side is).
pub const PROBES_PER_SAMPLE: usize = 5;

/// Walls remembered per probe site: the site's own and one per probe.
const WALLS_PER_SITE: usize = 1 + PROBES_PER_SAMPLE;

/// Most constraint rows one sample can have: its own and one per wall of its site.
pub const ROWS_PER_SAMPLE: usize = 1 + WALLS_PER_SITE;

/// A probe whose unit normal is within about 5 degrees of its sample's sees the same
/// wall and adds no row.
const SAME_WALL_COS: f64 = 0.996;

/// Gradients shorter than this carry no direction: the sample gets no row of its own
/// (its probes still give the walls around it).
const SHORTEST_GRADIENT: f64 = 1e-6;
/// A row whose right-hand side exceeds `v_max` by this share is left out: no twist
/// within the speed limits (to the solver's and the final check's tolerance, 1e-6) can
/// reach it.
const NEVER_BINDING_SLACK: f64 = 1e-3;
/// A row whose right-hand side lies below minus the most its sample's approach can be
/// by more than this share (rounding of the bound) proves the problem infeasible.
const OUTRUN_SLACK: f64 = 1e-9;

/// Which problem a solution answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveMode {
    /// Every constraint as DESIGN.md states it.
    Normal,
    /// The normal problem was infeasible; samples inside the margin may only not
    /// approach (S6).
    Recovery,
}

/// A velocity that satisfies every constraint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// Pivot velocity in the patient frame, m/s.
    pub v: V3,
    /// Angular velocity in the patient frame, rad/s (zero for the point model).
    pub w: V3,
    /// Constraints that hold with equality (within tolerance): where guidance acts.
    pub active_constraints: u32,
    /// Smallest `d_k - radius` over the samples, metres: the tool's clearance now, as
    /// the field sees it.
    pub min_clearance_m: f64,
    /// Samples closer to tissue than their margin (as the field sees it).
    pub inside_margin: u32,
    /// Rows the ridge probes added this cycle.
    pub probe_rows: u32,
    /// Probe sites queried this cycle (the others' walls were known).
    pub probe_sites: u32,
    pub iterations: u32,
    /// Which solver produced it (clarabel when the dense method did not converge).
    pub answered_by: Method,
    pub mode: SolveMode,
}

/// What a guidance step concluded; anything but `Solved` means hold (S6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    Solved(Solution),
    /// Not even the recovery problem could be solved (zero velocity is feasible there,
    /// so this is a numerical failure).
    Infeasible {
        min_clearance_m: f64,
    },
    /// The solve took longer than the time limit (its answer is not used).
    TimeLimit,
    /// The solver stopped without a trustworthy answer.
    SolverFailure {
        status: SolverStatus,
    },
    /// The field refused the query (non-finite pose).
    FieldError(QueryError),
    /// A number the step depends on was not finite: which one.
    NonFinite(NonFinite),
}

/// Which number was not finite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NonFinite {
    #[error("the field answered a non-finite distance")]
    FieldDistance,
    #[error("the field answered a non-finite gradient")]
    FieldGradient,
    #[error("the desired velocity is not finite")]
    Command,
    #[error("the solver returned a non-finite velocity")]
    Solution,
}

/// A wall one probe saw: its nearest tissue point and the unit normal there (away from
/// tissue). For any point `x`, `normal . (x - point)` is at most the distance from `x`
/// to that tissue point.
#[derive(Debug, Clone, Copy, Default)]
struct Wall {
    point: V3,
    normal: V3,
}

/// The walls seen from one probe site, the lattice point a sample is nearest to:
/// a function of the site and the field alone, so reusing it changes no answer.
#[derive(Debug, Clone, Copy, Default)]
struct SiteWalls {
    site: [i64; 3],
    known: bool,
    count: usize,
    walls: [Wall; WALLS_PER_SITE],
}

/// Errors building a problem.
#[derive(Debug, thiserror::Error)]
pub enum GuidanceError {
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error("the solver refused the problem: {0}")]
    Solver(String),
}

/// Which solver answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// The dense interior-point method of [`crate::dense_ipm`], with clarabel when it
    /// does not converge (the default).
    #[default]
    Dense,
    /// The dense method alone: when it neither converges nor proves infeasibility, the
    /// outcome is a solver failure (a hold) instead of a clarabel solve that can take
    /// milliseconds. For the real-time loop, where a bounded step time matters more.
    DenseOnly,
    /// clarabel alone (the reference).
    Clarabel,
}

/// Which problem is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Form {
    /// Linear velocity only, one sample at the pivot.
    Point,
    /// Linear and angular velocity, every sample of the tool.
    Rigid,
}

/// The QP for one tool, with every buffer a cycle needs.
pub struct GuidanceQp {
    tool: Tool,
    settings: GuidanceSettings,
    form: Form,
    method: Method,
    dense: DenseIpm,
    /// Constraint rows `[-n; -(r_k x n)]` of the current cycle: the samples' own rows,
    /// then the probes' (only the first `row_count` are in use).
    rows: Vec<[f64; 6]>,
    /// Right-hand sides of those rows (raised to 0 while recovering).
    row_b: Vec<f64>,
    /// The sample each row belongs to.
    row_sample: Vec<usize>,
    row_count: usize,
    /// Offset of the farthest sample from the pivot, patient frame (the tip's ball).
    tip: V3,
    solver: DefaultSolver<f64>,
    /// Values of `A` in its fixed CSC order (see [`GuidanceQp::build`]).
    a_values: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    points: Vec<V3>,
    distances: Vec<f64>,
    gradients: Vec<V3>,
    /// Whether each sample is within the probe band this cycle.
    probed: Vec<bool>,
    /// The walls around each sample's probe site, kept while the site stays the same.
    site_walls: Vec<SiteWalls>,
    /// Whether `site_walls` is reused across cycles (the bench compares without).
    remember_sites: bool,
    /// Whether rows that cannot bind are left out (the default; the bench measures
    /// writing them all).
    skip_unbindable_rows: bool,
    /// The field the remembered walls came from (its address).
    sites_field: usize,
    /// Sites probed this cycle: their sample, point, and the field there.
    site_owner: Vec<usize>,
    site_points: Vec<V3>,
    site_distances: Vec<f64>,
    site_gradients: Vec<V3>,
    /// Probes around those sites (`PROBES_PER_SAMPLE` per site, in site order).
    probe_points: Vec<V3>,
    probe_distances: Vec<f64>,
    probe_gradients: Vec<V3>,
    /// Which samples have a binding row at the last solution (all false unless it solved).
    binding: Vec<bool>,
    /// Seconds the field queries of the last solve took.
    query_s: f64,
    /// Each sample's margin, metres: `d_safe + radius` plus the between-samples bound.
    margin_m: f64,
    mode: SolveMode,
}

impl GuidanceQp {
    /// The rigid-tool (stick) problem for `tool`.
    pub fn rigid(tool: Tool, settings: GuidanceSettings) -> Result<Self, GuidanceError> {
        Self::build(tool, settings, Form::Rigid)
    }

    /// The point model: one sample at the pivot, radius `radius_m`, no rotation.
    pub fn point(radius_m: f64, settings: GuidanceSettings) -> Result<Self, GuidanceError> {
        let tool = Tool::from_samples(vec![[0.0; 3]], radius_m.clamp(0.0, 0.05)).expect("one sample at the origin");
        Self::build(tool, settings, Form::Point)
    }

    /// Rows in clarabel's problem: the linear rows, then the cones' (4 each: pivot, and
    /// for the rigid form angular speed and tip).
    fn build(tool: Tool, settings: GuidanceSettings, form: Form) -> Result<Self, GuidanceError> {
        settings.validate()?;
        let n = tool.samples.len();
        let capacity = n * ROWS_PER_SAMPLE;
        let vars = if form == Form::Rigid { 6 } else { 3 };
        let cones = if form == Form::Rigid { 3 } else { 1 };
        let rows = capacity + 4 * cones;
        // Column c: every linear row, then its entries in the cones. The pivot cone's
        // rows are capacity+1..4, the angular cone's capacity+5..8, the tip's
        // capacity+9..12: v columns appear in the pivot's and the tip's (one row each),
        // w columns in the angular cone's (one) and in all three of the tip's (its
        // map v - [r_tip]x w).
        let mut colptr = Vec::with_capacity(vars + 1);
        let mut rowval = Vec::new();
        let mut a_values = Vec::new();
        for c in 0..vars {
            colptr.push(rowval.len());
            for k in 0..capacity {
                rowval.push(k);
                // A representative start (walls below, along +z) so the first
                // factorisation is sound.
                a_values.push(if c == 2 && k < n { -1.0 } else { 0.0 });
            }
            if c < 3 {
                rowval.push(capacity + 1 + c);
                a_values.push(-1.0);
                if form == Form::Rigid {
                    rowval.push(capacity + 9 + c);
                    a_values.push(-1.0);
                }
            } else {
                rowval.push(capacity + 5 + (c - 3));
                a_values.push(-1.0);
                rowval.extend(capacity + 9..capacity + 12);
                a_values.extend([0.0; 3]);
            }
        }
        colptr.push(rowval.len());
        let a = CscMatrix::new(rows, vars, colptr, rowval, a_values.clone());
        let p_diag: Vec<f64> = (0..vars)
            .map(|c| if c < 3 { 2.0 * (1.0 + settings.lambda) } else { 2.0 * (settings.mu_m2 + settings.lambda) })
            .collect();
        let p = CscMatrix::new(vars, vars, (0..=vars).collect(), (0..vars).collect(), p_diag);
        let q = vec![0.0; vars];
        let mut b = vec![1.0; capacity];
        b.resize(rows, 0.0);
        let mut cone_list = vec![SupportedConeT::NonnegativeConeT(capacity)];
        cone_list.extend(std::iter::repeat_n(SupportedConeT::SecondOrderConeT(4), cones));
        let solver_settings = DefaultSettings {
            verbose: false,
            presolve_enable: false,
            equilibrate_enable: false,
            // clarabel 0.11 measures its time limit against the total of all its timers,
            // which keeps growing with every in-place data update, so after a few
            // thousand cycles it would report MaxTime at once. The iteration cap bounds
            // a solve instead, and `solve` checks the time itself.
            time_limit: f64::INFINITY,
            max_iter: 50,
            ..DefaultSettings::default()
        };
        let mut this = Self {
            method: Method::Dense,
            dense: DenseIpm::new(vars, capacity),
            rows: vec![[0.0; 6]; capacity],
            row_b: vec![0.0; capacity],
            row_sample: vec![0; capacity],
            row_count: 0,
            tip: [0.0; 3],
            points: vec![[0.0; 3]; n],
            distances: vec![0.0; n],
            gradients: vec![[0.0; 3]; n],
            probed: vec![false; n],
            site_walls: vec![SiteWalls::default(); n],
            remember_sites: true,
            skip_unbindable_rows: true,
            sites_field: 0,
            site_owner: vec![0; n],
            site_points: vec![[0.0; 3]; n],
            site_distances: vec![0.0; n],
            site_gradients: vec![[0.0; 3]; n],
            probe_points: vec![[0.0; 3]; n * PROBES_PER_SAMPLE],
            probe_distances: vec![0.0; n * PROBES_PER_SAMPLE],
            probe_gradients: vec![[0.0; 3]; n * PROBES_PER_SAMPLE],
            binding: vec![false; n],
            query_s: 0.0,
            margin_m: 0.0,
            mode: SolveMode::Normal,
            tool,
            settings,
            form,
            solver: DefaultSolver::new(&p, &q, &a, &b, &cone_list, solver_settings)
                .map_err(|e| GuidanceError::Solver(e.to_string()))?,
            a_values,
            b,
            q,
        };
        if !this.solver.is_data_update_allowed() {
            return Err(GuidanceError::Solver("clarabel does not allow in-place updates for this problem".into()));
        }
        this.set_cone_limits();
        this.margin_m = this.margin_for(&settings);
        Ok(this)
    }

    /// The cones' `t` rows in clarabel's `b`: the speed limits.
    fn set_cone_limits(&mut self) {
        let capacity = self.rows.len();
        self.b[capacity] = self.settings.v_max_m_s;
        if self.form == Form::Rigid {
            self.b[capacity + 4] = self.settings.w_max_rad_s;
            self.b[capacity + 8] = self.settings.v_max_m_s;
        }
    }

    /// Each sample's margin for `settings`: `d_safe + radius`, raised so that the
    /// surface between two samples keeps `d_safe + radius` (module doc).
    fn margin_for(&self, settings: &GuidanceSettings) -> f64 {
        let r = settings.d_safe_m + self.tool.radius_m;
        let r_low = (r - settings.field_error_m).max(1e-4);
        let h = self.tool.max_gap_m();
        r + ((r_low * r_low + h * h / 4.0).sqrt() - r_low)
    }

    /// Picks the solver (the bench and the property tests compare both).
    pub fn set_method(&mut self, method: Method) {
        self.method = method;
    }

    /// Whether the dense method tries its active-set solve first (the default; see
    /// [`DenseIpm::set_active_set_first`]). The bench times both.
    pub fn set_active_set_first(&mut self, on: bool) {
        self.dense.set_active_set_first(on);
    }

    pub fn settings(&self) -> &GuidanceSettings {
        &self.settings
    }

    pub fn tool(&self) -> &Tool {
        &self.tool
    }

    /// Changes `d_safe` between cycles (the source method sweeps 5 to 20 mm).
    pub fn set_d_safe(&mut self, d_safe_m: f64) -> Result<(), SettingsError> {
        let next = GuidanceSettings { d_safe_m, ..self.settings };
        next.validate()?;
        self.settings = next;
        self.margin_m = self.margin_for(&next);
        // How far along its normal a site probes depends on the margin.
        self.forget_walls();
        Ok(())
    }

    /// Drops the remembered walls: the next solve probes every site again. Solving
    /// with another field does this by itself (the field's address changes); a caller
    /// that changes a field in place must call it.
    pub fn forget_walls(&mut self) {
        self.site_walls.iter_mut().for_each(|site| site.known = false);
    }

    /// Whether rows whose right-hand side exceeds `v_max` are left out (the default;
    /// within the speed limits they hold for every twist, so the feasible set and the
    /// answer are the same either way, to the solver's tolerance; the bench measures the
    /// cost of writing them all).
    pub fn set_skip_unbindable_rows(&mut self, skip: bool) {
        self.skip_unbindable_rows = skip;
    }

    /// Whether walls seen at a probe site are reused while a sample stays nearest to
    /// it (the default; the answer is the same either way, the bench measures the
    /// cost of probing every cycle).
    pub fn set_remember_walls(&mut self, remember: bool) {
        self.remember_sites = remember;
        self.forget_walls();
    }

    /// The distance each sample's axis point keeps from tissue, metres: `d_safe`, the
    /// radius and the between-samples bound.
    pub fn sample_margin_m(&self) -> f64 {
        self.margin_m
    }

    /// Seconds the field queries of the last solve took (part of the solve's time).
    pub fn last_query_seconds(&self) -> f64 {
        self.query_s
    }

    /// The sample points of the last solve, patient frame.
    pub fn sample_points(&self) -> &[V3] {
        &self.points
    }

    /// The field's distances at the samples of the last solve, metres.
    pub fn sample_distances(&self) -> &[f64] {
        &self.distances
    }

    /// The field's gradients at the samples of the last solve (pointing away from tissue).
    pub fn sample_gradients(&self) -> &[V3] {
        &self.gradients
    }

    /// Which samples' constraints bind at the last solution (none unless it solved).
    pub fn binding_constraints(&self) -> &[bool] {
        &self.binding
    }

    /// The rows of the last solve as `(row, right-hand side, sample)`: `row . [v; w] <=
    /// rhs` (recovery's raised right-hand sides when it recovered).
    pub fn constraint_rows(&self) -> impl Iterator<Item = (&[f64; 6], f64, usize)> {
        (0..self.row_count).map(|i| (&self.rows[i], self.row_b[i], self.row_sample[i]))
    }

    /// Whether the twist `(v, w)` (patient frame) meets every row of the last solve and
    /// every speed limit, the tool's every sample included: how a caller checks a twist
    /// it can deliver only approximately (the arm near a singularity) before sending it.
    pub fn admits(&self, p: V3, v: V3, w: V3) -> bool {
        let s = &self.settings;
        let rows_hold = self.constraint_rows().all(|(row, rhs, _)| row_value(row, v, w) <= rhs + CONSTRAINT_TOLERANCE);
        let speed_ok = |x: V3, limit: f64| vec3::norm(x) <= limit * (1.0 + 1e-6);
        let w = if self.form == Form::Rigid { w } else { [0.0; 3] };
        rows_hold
            && speed_ok(w, s.w_max_rad_s)
            && self.points.iter().all(|x| speed_ok(vec3::add(v, vec3::cross(w, vec3::sub(*x, p))), s.v_max_m_s))
    }

    /// One guidance step: the safe velocity closest to `(v_des, w_des)` for the tool's
    /// pivot at `p` with orientation `orientation`, timed by the machine's clock.
    /// Allocation-free.
    pub fn solve(&mut self, field: &dyn DistanceField, p: V3, orientation: Quat, v_des: V3, w_des: V3) -> Outcome {
        self.solve_timed(field, p, orientation, v_des, w_des, &mut crate::clock::MonotonicClock::starting_now())
    }

    /// [`GuidanceQp::solve`] with the time (the field queries' duration and the time
    /// limit) read from `clock` and nowhere else: three readings when it solves.
    pub fn solve_timed(
        &mut self,
        field: &dyn DistanceField,
        p: V3,
        orientation: Quat,
        v_des: V3,
        w_des: V3,
        clock: &mut dyn crate::clock::Clock,
    ) -> Outcome {
        let started = clock.now_ns();
        let elapsed_s = |clock: &mut dyn crate::clock::Clock| crate::clock::seconds_between(started, clock.now_ns());
        self.binding.iter_mut().for_each(|b| *b = false);
        self.row_count = 0;
        self.mode = SolveMode::Normal;
        if !v_des.iter().chain(&w_des).all(|x| x.is_finite()) {
            return Outcome::NonFinite(NonFinite::Command);
        }
        self.tool.place(p, orientation, &mut self.points);
        if let Err(e) = field.query(&self.points, &mut self.distances, &mut self.gradients) {
            self.query_s = elapsed_s(clock);
            return Outcome::FieldError(e);
        }
        if let Some(bad) = non_finite(&self.distances, &self.gradients) {
            return Outcome::NonFinite(bad);
        }
        // The data address, not the vtable's: one field always has one.
        let field_address = field as *const dyn DistanceField as *const () as usize;
        if field_address != self.sites_field || !self.remember_sites {
            self.forget_walls();
            self.sites_field = field_address;
        }
        let (min_clearance_m, inside_margin, sites) = self.sample_rows(p);
        let sited = field.query(
            &self.site_points[..sites],
            &mut self.site_distances[..sites],
            &mut self.site_gradients[..sites],
        );
        if let Err(e) = sited {
            self.query_s = elapsed_s(clock);
            return Outcome::FieldError(e);
        }
        if let Some(bad) = non_finite(&self.site_distances[..sites], &self.site_gradients[..sites]) {
            return Outcome::NonFinite(bad);
        }
        let probes = self.place_probes(sites);
        let probed = field.query(
            &self.probe_points[..probes],
            &mut self.probe_distances[..probes],
            &mut self.probe_gradients[..probes],
        );
        self.query_s = elapsed_s(clock);
        if let Err(e) = probed {
            return Outcome::FieldError(e);
        }
        if let Some(bad) = non_finite(&self.probe_distances[..probes], &self.probe_gradients[..probes]) {
            return Outcome::NonFinite(bad);
        }
        self.remember_walls(sites);
        let probe_rows = self.wall_rows(p);
        let far = self.tool.farthest_sample();
        self.tip = vec3::sub(self.points[far], p);

        // A row no twist within the speed limits can meet is infeasible by plain
        // arithmetic, whatever the solvers would make of it: barely so (a sample 0.2 %
        // too deep for v_max to lift it out at eta's rate) left both solvers at their
        // caps without a certificate, and the arm held instead of recovering.
        let normal = if self.a_row_outruns_the_speed_limits(p) {
            Err(Outcome::Infeasible { min_clearance_m })
        } else {
            self.solve_rows(v_des, w_des)
        };
        let (x, iterations, answered_by) = match normal {
            Ok(answer) => answer,
            Err(Outcome::Infeasible { .. }) => {
                // S6: samples inside the margin may no longer approach; zero is feasible.
                self.mode = SolveMode::Recovery;
                self.row_b[..self.row_count].iter_mut().for_each(|b| *b = b.max(0.0));
                match self.solve_rows(v_des, w_des) {
                    Ok(answer) => answer,
                    Err(Outcome::Infeasible { .. }) => return Outcome::Infeasible { min_clearance_m },
                    Err(other) => return other,
                }
            }
            Err(other) => return other,
        };
        if elapsed_s(clock) > self.settings.time_limit_s {
            return Outcome::TimeLimit;
        }
        if !x.iter().all(|v| v.is_finite()) {
            return Outcome::NonFinite(NonFinite::Solution);
        }
        let v = [x[0], x[1], x[2]];
        let w = if self.form == Form::Rigid { [x[3], x[4], x[5]] } else { [0.0; 3] };
        // Trust, but verify: every row and limit, in our own arithmetic (NaN fails).
        if !self.admits(p, v, w) {
            return Outcome::SolverFailure { status: SolverStatus::Solved };
        }
        let mut active = 0;
        for i in 0..self.row_count {
            if row_value(&self.rows[i], v, w) >= self.row_b[i] - CONSTRAINT_TOLERANCE {
                active += 1;
                self.binding[self.row_sample[i]] = true;
            }
        }
        Outcome::Solved(Solution {
            v,
            w,
            active_constraints: active,
            min_clearance_m,
            inside_margin,
            probe_rows,
            probe_sites: sites as u32,
            iterations,
            answered_by,
            mode: self.mode,
        })
    }

    /// Each sample's own row (unit normal, its distance); marks the samples within the
    /// probe band and lists the probe sites whose walls are not known yet. Returns the
    /// least clearance, the samples inside the margin and the number of sites to probe.
    fn sample_rows(&mut self, p: V3) -> (f64, u32, usize) {
        let s = self.settings;
        let margin = self.margin_m;
        let pitch = self.site_pitch();
        let mut min_clearance_m = f64::INFINITY;
        let mut inside = 0;
        let mut sites = 0;
        for k in 0..self.points.len() {
            let d = self.distances[k];
            min_clearance_m = min_clearance_m.min(d - self.tool.radius_m);
            inside += (d < margin) as u32;
            let g = self.gradients[k];
            let length = vec3::norm(g);
            if length > SHORTEST_GRADIENT {
                let lever = vec3::sub(self.points[k], p);
                self.push_row(vec3::scale(g, 1.0 / length), lever, s.eta_per_s * (d - margin), k);
            }
            self.probed[k] = s.probe_band_m > 0.0 && d - margin < s.probe_band_m;
            if !self.probed[k] {
                continue;
            }
            // The lattice point nearest the sample (half a probe radius apart, so the
            // site is within 0.43 probe radii of the sample).
            let site = self.points[k].map(|x| (x / pitch).round() as i64);
            let known = &self.site_walls[k];
            if !(known.known && known.site == site) {
                self.site_walls[k] = SiteWalls { site, ..SiteWalls::default() };
                self.site_owner[sites] = k;
                self.site_points[sites] = site.map(|i| i as f64 * pitch);
                sites += 1;
            }
        }
        (min_clearance_m, inside, sites)
    }

    /// Lattice spacing of the probe sites, metres.
    fn site_pitch(&self) -> f64 {
        0.5 * self.settings.probe_radius_m
    }

    /// Probe points around each new site: four at the probe radius across the wall's
    /// normal there, and one along it, past the middle between this wall and any facing
    /// wall near enough to bind (one `margin + band` away at most). Returns their number.
    fn place_probes(&mut self, sites: usize) -> usize {
        let s = self.settings;
        let reach = self.margin_m + s.probe_band_m;
        let mut probes = 0;
        for i in 0..sites {
            let g = self.site_gradients[i];
            let length = vec3::norm(g);
            let (t1, t2, away) = if length > SHORTEST_GRADIENT {
                let normal = vec3::scale(g, 1.0 / length);
                let (t1, t2) = vec3::orthonormal_pair(normal);
                (t1, t2, normal)
            } else {
                ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
            };
            let beyond_middle = s.probe_radius_m.max(0.5 * (reach - self.site_distances[i]) + s.probe_radius_m);
            let (t1, t2) = (vec3::scale(t1, s.probe_radius_m), vec3::scale(t2, s.probe_radius_m));
            for offset in [t1, vec3::scale(t1, -1.0), t2, vec3::scale(t2, -1.0), vec3::scale(away, beyond_middle)] {
                self.probe_points[probes] = vec3::add(self.site_points[i], offset);
                probes += 1;
            }
        }
        probes
    }

    /// Stores the walls the new sites and their probes saw (each site's own, then its
    /// probes'), for the rows of this and later cycles.
    fn remember_walls(&mut self, sites: usize) {
        for i in 0..sites {
            let mut walls = SiteWalls { known: true, ..self.site_walls[self.site_owner[i]] };
            let seen = std::iter::once((self.site_points[i], self.site_distances[i], self.site_gradients[i])).chain(
                (i * PROBES_PER_SAMPLE..(i + 1) * PROBES_PER_SAMPLE)
                    .map(|j| (self.probe_points[j], self.probe_distances[j], self.probe_gradients[j])),
            );
            for (y, d, g) in seen {
                let length = vec3::norm(g);
                if length > SHORTEST_GRADIENT {
                    let normal = vec3::scale(g, 1.0 / length);
                    walls.walls[walls.count] = Wall { point: vec3::sub(y, vec3::scale(normal, d)), normal };
                    walls.count += 1;
                }
            }
            self.site_walls[self.site_owner[i]] = walls;
        }
    }

    /// The rows of the walls around each probed sample that its own row does not
    /// describe: for the wall through `point` with `normal`, the distance
    /// `normal . (x_k - point)` (a lower bound of the distance to that tissue point,
    /// exact for a flat wall). Returns their number.
    fn wall_rows(&mut self, p: V3) -> u32 {
        let s = self.settings;
        let margin = self.margin_m;
        let mut added = 0;
        for k in 0..self.points.len() {
            if !self.probed[k] {
                continue;
            }
            let own = self.gradients[k];
            let own_length = vec3::norm(own);
            let x = self.points[k];
            let lever = vec3::sub(x, p);
            let walls = self.site_walls[k];
            for wall in &walls.walls[..walls.count] {
                if own_length > SHORTEST_GRADIENT && vec3::dot(wall.normal, own) > SAME_WALL_COS * own_length {
                    continue;
                }
                let distance = vec3::dot(wall.normal, vec3::sub(x, wall.point));
                if distance - margin >= s.probe_band_m {
                    continue;
                }
                added += self.push_row(wall.normal, lever, s.eta_per_s * (distance - margin), k) as u32;
            }
        }
        added
    }

    /// Writes the row `-normal . (v + w x lever) <= rhs` for `sample`, unless it can
    /// never bind (see the module's notes); returns whether it was written.
    fn push_row(&mut self, normal: V3, lever: V3, rhs: f64, sample: usize) -> bool {
        if self.skip_unbindable_rows && rhs > self.settings.v_max_m_s * (1.0 + NEVER_BINDING_SLACK) {
            return false;
        }
        let i = self.row_count;
        let rn = vec3::cross(lever, normal);
        self.rows[i] = if self.form == Form::Rigid {
            [-normal[0], -normal[1], -normal[2], -rn[0], -rn[1], -rn[2]]
        } else {
            [-normal[0], -normal[1], -normal[2], 0.0, 0.0, 0.0]
        };
        self.row_b[i] = rhs;
        self.row_sample[i] = sample;
        self.row_count += 1;
        true
    }

    /// Whether some row asks its sample to move away faster than any twist within the
    /// speed limits can move it: a proof, in plain arithmetic, that the normal problem is
    /// infeasible. A sample at lever `r` moves at `v + w x r`; writing `r = t r_tip + e`
    /// with `t` in [0, 1] the nearest point of the pivot-to-tip segment, that is
    /// `(1 - t) v + t (v + w x r_tip) + w x e`, so its speed is at most
    /// `v_max + w_max |e|` by the pivot's, the tip's and the angular balls (`e = 0` on a
    /// stick). A row `-n . u <= b` with `b < -|n| (v_max + w_max |e|)` cannot hold.
    fn a_row_outruns_the_speed_limits(&self, p: V3) -> bool {
        let s = self.settings;
        let tip = self.tip;
        let tip_sq = vec3::dot(tip, tip);
        (0..self.row_count).any(|i| {
            let row = &self.rows[i];
            let off_axis_speed = if self.form == Form::Rigid {
                let lever = vec3::sub(self.points[self.row_sample[i]], p);
                let t = if tip_sq > 0.0 { (vec3::dot(lever, tip) / tip_sq).clamp(0.0, 1.0) } else { 0.0 };
                s.w_max_rad_s * vec3::norm(vec3::sub(lever, vec3::scale(tip, t)))
            } else {
                0.0
            };
            let fastest_approach = (s.v_max_m_s + off_axis_speed) * vec3::norm([row[0], row[1], row[2]]);
            self.row_b[i] < -fastest_approach * (1.0 + OUTRUN_SLACK)
        })
    }

    /// Solves this cycle's rows with the chosen method. `Err` is the outcome to report
    /// (`Infeasible` when the rows and limits admit no velocity).
    fn solve_rows(&mut self, v_des: V3, w_des: V3) -> Result<([f64; 6], u32, Method), Outcome> {
        let s = self.settings;
        match self.method {
            Method::Dense | Method::DenseOnly => {
                let (h, q) = dense_cost(&s, v_des, w_des);
                let problem = DenseProblem {
                    a: &self.rows[..self.row_count],
                    b: &self.row_b[..self.row_count],
                    h,
                    q,
                    limits: [s.v_max_m_s, s.w_max_rad_s],
                    tip: self.tip,
                };
                match self.dense.solve(&problem) {
                    DenseOutcome::Solved { x, iterations } => Ok((x, iterations, Method::Dense)),
                    DenseOutcome::Infeasible { .. } => Err(Outcome::Infeasible { min_clearance_m: f64::NAN }),
                    DenseOutcome::NotConverged if self.method == Method::DenseOnly => {
                        Err(Outcome::SolverFailure { status: SolverStatus::MaxIterations })
                    }
                    DenseOutcome::NotConverged => {
                        self.solve_clarabel(v_des, w_des).map(|(x, iterations)| (x, iterations, Method::Clarabel))
                    }
                }
            }
            Method::Clarabel => {
                self.solve_clarabel(v_des, w_des).map(|(x, iterations)| (x, iterations, Method::Clarabel))
            }
        }
    }

    /// The reference path: the rows of this cycle into clarabel's `A`, `b`, `q`, then its
    /// interior-point solve. `Err` is the outcome to report when it found no answer.
    fn solve_clarabel(&mut self, v_des: V3, w_des: V3) -> Result<([f64; 6], u32), Outcome> {
        let capacity = self.rows.len();
        let s = self.settings;
        let vars = if self.form == Form::Rigid { 6 } else { 3 };
        let column = |c: usize| if c < 3 { c * (capacity + 2) } else { 3 * (capacity + 2) + (c - 3) * (capacity + 4) };
        for c in 0..vars {
            let start = if self.form == Form::Rigid { column(c) } else { c * (capacity + 1) };
            for k in 0..capacity {
                self.a_values[start + k] = if k < self.row_count { self.rows[k][c] } else { 0.0 };
            }
            if c >= 3 {
                // The tip cone's rows hold -(v - [r]x w): +[r]x in the w columns.
                let [tx, ty, tz] = self.tip;
                let skew_column = [[0.0, tz, -ty], [-tz, 0.0, tx], [ty, -tx, 0.0]][c - 3];
                self.a_values[start + capacity + 1..start + capacity + 4].copy_from_slice(&skew_column);
            }
        }
        for k in 0..capacity {
            self.b[k] = if k < self.row_count { self.row_b[k] } else { 1.0 };
        }
        for c in 0..3 {
            self.q[c] = -2.0 * v_des[c];
            if self.form == Form::Rigid {
                self.q[3 + c] = -2.0 * s.mu_m2 * w_des[c];
            }
        }
        let updated = self
            .solver
            .update_A(&self.a_values)
            .and_then(|_| self.solver.update_b(&self.b))
            .and_then(|_| self.solver.update_q(&self.q));
        if updated.is_err() {
            return Err(Outcome::SolverFailure { status: SolverStatus::Unsolved });
        }
        self.solver.solve();
        let solution = &self.solver.solution;
        match solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(Outcome::Infeasible { min_clearance_m: f64::NAN });
            }
            SolverStatus::MaxTime => return Err(Outcome::TimeLimit),
            status => return Err(Outcome::SolverFailure { status }),
        }
        let mut x = [0.0; 6];
        x[..vars].copy_from_slice(&solution.x[..vars]);
        Ok((x, solution.iterations))
    }
}

/// The cost `||v - v_des||^2 + lambda ||v||^2 + mu ||w - w_des||^2 + lambda ||w||^2` as
/// the dense method takes it, `1/2 x'Hx + q'x` (constants dropped): `H`'s diagonal and `q`.
pub(crate) fn dense_cost(s: &GuidanceSettings, v_des: V3, w_des: V3) -> ([f64; 6], [f64; 6]) {
    let h_v = 2.0 * (1.0 + s.lambda);
    let h_w = 2.0 * (s.mu_m2 + s.lambda);
    let h = [h_v, h_v, h_v, h_w, h_w, h_w];
    let q = [
        -2.0 * v_des[0],
        -2.0 * v_des[1],
        -2.0 * v_des[2],
        -2.0 * s.mu_m2 * w_des[0],
        -2.0 * s.mu_m2 * w_des[1],
        -2.0 * s.mu_m2 * w_des[2],
    ];
    (h, q)
}

/// `row . [v; w]`: the approach rate a row bounds.
#[inline]
fn row_value(row: &[f64; 6], v: V3, w: V3) -> f64 {
    row[0] * v[0] + row[1] * v[1] + row[2] * v[2] + row[3] * w[0] + row[4] * w[1] + row[5] * w[2]
}

/// The first kind of non-finite number among a batch's answers.
fn non_finite(distances: &[f64], gradients: &[V3]) -> Option<NonFinite> {
    if !distances.iter().all(|d| d.is_finite()) {
        return Some(NonFinite::FieldDistance);
    }
    if !gradients.iter().flatten().all(|g| g.is_finite()) {
        return Some(NonFinite::FieldGradient);
    }
    None
}

/// The velocity a commanded pose asks for: position error over `dt`, and the rotation
/// `q_cmd * q_cur^-1` as a rotation vector over `dt` (both in the patient frame).
pub fn desired_velocity(p: V3, q: Quat, p_cmd: V3, q_cmd: Quat, dt_s: f64) -> (V3, V3) {
    let v = vec3::scale(vec3::sub(p_cmd, p), 1.0 / dt_s);
    let w = vec3::scale(vec3::rotation_vector(vec3::mul(q_cmd, vec3::conjugate(q))), 1.0 / dt_s);
    (v, w)
}
