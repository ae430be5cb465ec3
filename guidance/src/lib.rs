//! Guidance: the follower's per-cycle safety QP (DESIGN.md "Guidance"). It turns the
//! velocity a command asks for into the closest velocity that lets no sample point of
//! the tool approach tissue faster than `eta (d - d_safe)`, within speed limits.
//!
//! - [`settings`]: `d_safe`, `eta`, `lambda`, `mu` and the speed limits, with units and
//!   validation.
//! - [`tool`]: the straight stick of the source method and any rigid tool given as
//!   sample points in the flange frame.
//! - [`qp`]: the point and rigid-tool problems, built once and updated in place each
//!   cycle, solved by the dense interior-point method of [`dense_ipm`] with clarabel as
//!   reference and fallback; outcomes are values and the caller holds on anything
//!   but [`qp::Outcome::Solved`] (S6).
//! - [`clock`]: the monotonic clock a solve reads, passed in (recorded and replayed by
//!   the follower).
//! - [`clearance`]: the whole tool's clearance against a reference distance (S8).
//! - [`closed_form`]: the point model's exact solution for one constraint, the
//!   cross-check of the solver.
//!
//! What judges guidance offline (the closed-loop study, its routes and the primitive
//! baseline) lives in `follower-analysis`, so the follower's real-time binary links none
//! of it.

pub mod clearance;
pub mod clock;
pub mod closed_form;
pub mod dense_ipm;
pub mod qp;
pub mod settings;
pub mod testing;
pub mod tool;
pub mod vec3;

pub use clock::{Clock, MonotonicClock};
pub use qp::{GuidanceQp, Method, NonFinite, Outcome, Solution, SolveMode};
pub use settings::GuidanceSettings;
pub use tool::Tool;
