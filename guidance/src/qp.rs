//! The safety QP of DESIGN.md, built once per tool and updated in place every cycle.
//!
//! Variables `x = [v; w]` (pivot velocity, angular velocity), or `x = v` for the point
//! model. Clarabel solves `min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K` with
//! - `P = 2 diag((1 + lambda) I, (mu + lambda) I)`, `q = -2 [v_des; mu w_des]`
//!   (the DESIGN.md cost up to a constant);
//! - one nonnegative row per sample `k`: `-g_k . v - (r_k x g_k) . w <= eta (d_k - d_safe - radius)`
//!   with `r_k = x_k - p` (the velocity of sample `k` is `v + w x r_k`, and
//!   `(w x r) . g = w . (r x g)`);
//! - a second-order cone `|v| <= v_max`, and one for `|w| <= w_max`.
//!
//! Each cycle fills the constraint rows once and solves with the dense interior-point
//! method of [`crate::dense_ipm`] (about ten times faster than clarabel on this shape);
//! when that does not converge, and always under [`Method::Clarabel`], clarabel solves
//! the same problem. Its sparsity pattern never changes, so each cycle only overwrites
//! the values of `A`, `b` and `q` (clarabel's data-updating API; presolve and
//! equilibration are off so the updates are allowed and exact). There are no slack variables: when the constraints
//! cannot all hold (a point is already closer than `d_safe` and cannot retreat fast
//! enough within the speed limits, or two walls pinch the tool) the outcome is
//! `Infeasible` and the caller holds, as DESIGN.md S6 requires. A solution the solver
//! calls solved is checked against every constraint again before it is returned.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use neural_field::{DistanceField, QueryError};

use crate::dense_ipm::{DenseIpm, DenseOutcome, DenseProblem};
use crate::settings::{GuidanceSettings, SettingsError};
use crate::tool::Tool;
use crate::vec3::{self, Quat, V3};

/// How far a returned velocity may violate a constraint, m/s (solver tolerance).
pub const CONSTRAINT_TOLERANCE: f64 = 1e-6;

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
    pub iterations: u32,
    /// Which solver produced it (clarabel when the dense method did not converge).
    pub answered_by: Method,
}

/// What a guidance step concluded; anything but `Solved` means hold (S6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    Solved(Solution),
    /// No velocity satisfies every constraint and limit.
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
    /// Constraint rows `[-g_k; -(r_k x g_k)]` of the current cycle.
    rows: Vec<[f64; 6]>,
    solver: DefaultSolver<f64>,
    /// Values of `A` in its fixed CSC order: column-major, `n + 1` per column.
    a_values: Vec<f64>,
    b: Vec<f64>,
    q: Vec<f64>,
    points: Vec<V3>,
    distances: Vec<f64>,
    gradients: Vec<V3>,
    /// Which constraints bind at the last solution (all false unless it solved).
    binding: Vec<bool>,
    /// Seconds the field query of the last solve took.
    query_s: f64,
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

    fn build(tool: Tool, settings: GuidanceSettings, form: Form) -> Result<Self, GuidanceError> {
        settings.validate()?;
        let n = tool.samples.len();
        let vars = if form == Form::Rigid { 6 } else { 3 };
        let rows = n + 4 * (vars / 3);
        // Column c: the n constraint rows, then the row of its speed cone.
        let mut colptr = Vec::with_capacity(vars + 1);
        let mut rowval = Vec::with_capacity(vars * (n + 1));
        for c in 0..vars {
            colptr.push(c * (n + 1));
            rowval.extend(0..n);
            // Cone rows: [t, v_x, v_y, v_z] at n..n+4, then [t, w_x, w_y, w_z].
            rowval.push(n + 4 * (c / 3) + 1 + c % 3);
        }
        colptr.push(vars * (n + 1));
        // A representative start (gradients along +z) so the first factorisation is sound.
        let mut a_values = vec![0.0; vars * (n + 1)];
        for c in 0..vars {
            for k in 0..n {
                a_values[c * (n + 1) + k] = if c == 2 { -1.0 } else { 0.0 };
            }
            a_values[c * (n + 1) + n] = -1.0;
        }
        let a = CscMatrix::new(rows, vars, colptr, rowval, a_values.clone());
        let p_diag: Vec<f64> = (0..vars)
            .map(|c| if c < 3 { 2.0 * (1.0 + settings.lambda) } else { 2.0 * (settings.mu_m2 + settings.lambda) })
            .collect();
        let p = CscMatrix::new(vars, vars, (0..=vars).collect(), (0..vars).collect(), p_diag);
        let q = vec![0.0; vars];
        let mut b = vec![0.0; rows];
        b[n] = settings.v_max_m_s;
        if form == Form::Rigid {
            b[n + 4] = settings.w_max_rad_s;
        }
        let mut cones = vec![SupportedConeT::NonnegativeConeT(n), SupportedConeT::SecondOrderConeT(4)];
        if form == Form::Rigid {
            cones.push(SupportedConeT::SecondOrderConeT(4));
        }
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
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, solver_settings)
            .map_err(|e| GuidanceError::Solver(e.to_string()))?;
        if !solver.is_data_update_allowed() {
            return Err(GuidanceError::Solver("clarabel does not allow in-place updates for this problem".into()));
        }
        Ok(Self {
            method: Method::Dense,
            dense: DenseIpm::new(vars, n),
            rows: vec![[0.0; 6]; n],
            points: vec![[0.0; 3]; n],
            distances: vec![0.0; n],
            gradients: vec![[0.0; 3]; n],
            binding: vec![false; n],
            query_s: 0.0,
            tool,
            settings,
            form,
            solver,
            a_values,
            b,
            q,
        })
    }

    /// Picks the solver (the bench and the property tests compare both).
    pub fn set_method(&mut self, method: Method) {
        self.method = method;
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
        Ok(())
    }

    /// Seconds the field query of the last solve took (part of the solve's time).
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

    /// One guidance step: the safe velocity closest to `(v_des, w_des)` for the tool's
    /// pivot at `p` with orientation `orientation`. Allocation-free.
    pub fn solve(&mut self, field: &dyn DistanceField, p: V3, orientation: Quat, v_des: V3, w_des: V3) -> Outcome {
        let started = std::time::Instant::now();
        self.binding.iter_mut().for_each(|b| *b = false);
        self.tool.place(p, orientation, &mut self.points);
        let queried = field.query(&self.points, &mut self.distances, &mut self.gradients);
        self.query_s = started.elapsed().as_secs_f64();
        if let Err(e) = queried {
            return Outcome::FieldError(e);
        }
        let n = self.points.len();
        let s = self.settings;
        let margin = s.d_safe_m + self.tool.radius_m;
        let mut min_clearance_m = f64::INFINITY;
        for k in 0..n {
            let g = self.gradients[k];
            let rg = vec3::cross(vec3::sub(self.points[k], p), g);
            let rigid = self.form == Form::Rigid;
            self.rows[k] = if rigid {
                [-g[0], -g[1], -g[2], -rg[0], -rg[1], -rg[2]]
            } else {
                [-g[0], -g[1], -g[2], 0.0, 0.0, 0.0]
            };
            self.b[k] = s.eta_per_s * (self.distances[k] - margin);
            min_clearance_m = min_clearance_m.min(self.distances[k] - self.tool.radius_m);
        }
        let (x, iterations, answered_by) = match self.method {
            Method::Dense | Method::DenseOnly => {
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
                let problem =
                    DenseProblem { a: &self.rows, b: &self.b[..n], h, q, limits: [s.v_max_m_s, s.w_max_rad_s] };
                match self.dense.solve(&problem) {
                    DenseOutcome::Solved { x, iterations } => (x, iterations, Method::Dense),
                    DenseOutcome::Infeasible { .. } => return Outcome::Infeasible { min_clearance_m },
                    DenseOutcome::NotConverged if self.method == Method::DenseOnly => {
                        return Outcome::SolverFailure { status: SolverStatus::MaxIterations };
                    }
                    DenseOutcome::NotConverged => match self.solve_clarabel(v_des, w_des, min_clearance_m) {
                        Ok((x, iterations)) => (x, iterations, Method::Clarabel),
                        Err(outcome) => return outcome,
                    },
                }
            }
            Method::Clarabel => match self.solve_clarabel(v_des, w_des, min_clearance_m) {
                Ok((x, iterations)) => (x, iterations, Method::Clarabel),
                Err(outcome) => return outcome,
            },
        };
        if started.elapsed().as_secs_f64() > s.time_limit_s {
            return Outcome::TimeLimit;
        }
        let v = [x[0], x[1], x[2]];
        let w = if self.form == Form::Rigid { [x[3], x[4], x[5]] } else { [0.0; 3] };
        // Trust, but verify: every constraint and limit, in our own arithmetic.
        let mut active = 0;
        for k in 0..n {
            let lhs = -vec3::dot(self.gradients[k], v)
                - vec3::dot(vec3::cross(vec3::sub(self.points[k], p), self.gradients[k]), w);
            if lhs > self.b[k] + CONSTRAINT_TOLERANCE {
                self.binding.iter_mut().for_each(|b| *b = false);
                return Outcome::SolverFailure { status: SolverStatus::Solved };
            }
            if lhs >= self.b[k] - CONSTRAINT_TOLERANCE {
                active += 1;
                self.binding[k] = true;
            }
        }
        if vec3::norm(v) > s.v_max_m_s * (1.0 + 1e-6) || vec3::norm(w) > s.w_max_rad_s * (1.0 + 1e-6) {
            self.binding.iter_mut().for_each(|b| *b = false);
            return Outcome::SolverFailure { status: SolverStatus::Solved };
        }
        Outcome::Solved(Solution { v, w, active_constraints: active, min_clearance_m, iterations, answered_by })
    }

    /// The reference path: the rows of this cycle into clarabel's `A`, `b`, `q`, then its
    /// interior-point solve. `Err` is the outcome to report when it found no answer.
    fn solve_clarabel(&mut self, v_des: V3, w_des: V3, min_clearance_m: f64) -> Result<([f64; 6], u32), Outcome> {
        let n = self.points.len();
        let s = self.settings;
        let vars = if self.form == Form::Rigid { 6 } else { 3 };
        for k in 0..n {
            for c in 0..vars {
                self.a_values[c * (n + 1) + k] = self.rows[k][c];
            }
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
                return Err(Outcome::Infeasible { min_clearance_m });
            }
            SolverStatus::MaxTime => return Err(Outcome::TimeLimit),
            status => return Err(Outcome::SolverFailure { status }),
        }
        let mut x = [0.0; 6];
        x[..vars].copy_from_slice(&solution.x[..vars]);
        Ok((x, solution.iterations))
    }
}

/// The velocity a commanded pose asks for: position error over `dt`, and the rotation
/// `q_cmd * q_cur^-1` as a rotation vector over `dt` (both in the patient frame).
pub fn desired_velocity(p: V3, q: Quat, p_cmd: V3, q_cmd: Quat, dt_s: f64) -> (V3, V3) {
    let v = vec3::scale(vec3::sub(p_cmd, p), 1.0 / dt_s);
    let w = vec3::scale(vec3::rotation_vector(vec3::mul(q_cmd, vec3::conjugate(q))), 1.0 / dt_s);
    (v, w)
}
